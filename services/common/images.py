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


_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_frame_header(data: bytes) -> tuple[int, int, int] | None:
    """(width, height, colour components) of a JPEG's frame header, walking its markers; None if unreadable."""
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if length < 2:
            return None
        if marker in _JPEG_SOF:
            if i + 10 > n:
                return None
            return (int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big"),
                    int(data[i + 9]))
        if marker == 0xDA:  # start of scan before any frame header
            return None
        i += 2 + length
    return None


def compressed_size(data: bytes, fmt: str) -> tuple[int, int] | None:
    """(width, height) a JPEG or PNG says it has, read from its header without decoding it; None if the header
    cannot be read. Lets a decoder refuse a frame before it allocates what the header claims."""
    if fmt == "png":
        if len(data) >= 24 and data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR":
            return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        return None
    header = _jpeg_frame_header(data) if fmt == "jpeg" else None
    return None if header is None else header[:2]


def compressed_is_mono(data: bytes, fmt: str) -> bool:
    """A one-component (grayscale) JPEG or a grayscale PNG, read from its header."""
    if fmt == "png":
        return len(data) >= 26 and data[12:16] == b"IHDR" and data[25] in (0, 4)
    header = _jpeg_frame_header(data) if fmt == "jpeg" else None
    return header is not None and header[2] == 1
