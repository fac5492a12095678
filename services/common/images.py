"""Frames <-> image messages (raw bgr8/mono8 or JPEG)."""

from __future__ import annotations

from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

from schemas import CompressedImage, Header, RawImage

Frame = NDArray[np.uint8]


def frame_to_raw(frame: Frame, header: Header) -> RawImage:
    if frame.ndim == 2:
        enc = "mono8"
    elif frame.ndim == 3 and frame.shape[2] == 3:
        enc = "bgr8"
    else:
        raise ValueError(f"frame shape {frame.shape} is neither HxW nor HxWx3")
    f = np.ascontiguousarray(frame, dtype=np.uint8)
    h, w = f.shape[:2]
    return RawImage(header=header, width=w, height=h, encoding=enc, step=f.strides[0], data=memoryview(f).cast("B"))  # type: ignore[arg-type]


def frame_to_jpeg(frame: Frame, header: Header, quality: int = 90) -> CompressedImage:
    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return CompressedImage(header=header, format="jpeg", data=buf.tobytes())


def image_to_array(msg: RawImage | CompressedImage) -> Frame:
    """Pixels of an image message as an HxW or HxWx3 uint8 array (a view for raw bgr8/mono8)."""
    if isinstance(msg, CompressedImage):
        arr = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
        if arr is None:
            raise ValueError(f"cannot decode {msg.format} image")
        return cast(Frame, arr)
    ch = 3 if msg.encoding == "bgr8" else 1
    a = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)[:, : msg.width * ch]
    return a.reshape(msg.height, msg.width, ch) if ch == 3 else a
