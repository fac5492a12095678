"""Frames <-> image messages (raw bgr8/mono8, JPEG or PNG): the one place where frame bytes become pixels."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from schemas import CompressedImage, Header, RawImage

Frame = NDArray[np.uint8]

#: without camera_info, the most pixels a compressed frame may claim (4096 x 4096; decoded that is 48 MiB)
MAX_PIXELS_UNKNOWN = 4096 * 4096


class BadFrame(ValueError):
    """An image message whose bytes are not a usable frame; ``reason`` names the kind (a stage's counter suffix):
    ``bad_size``, ``bad_image`` or ``size_mismatch``."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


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


def raw_to_array(msg: RawImage) -> Frame:
    """The pixels of a raw frame, H x W x 3 (bgr8) or H x W (mono8), a view of its bytes; BadFrame if its bytes
    do not fit its size."""
    channels = 3 if msg.encoding == "bgr8" else 1
    if msg.width <= 0 or msg.height <= 0 or msg.step < msg.width * channels:
        raise BadFrame("bad_size", f"frame seq {msg.header.seq}: size {msg.width}x{msg.height} step {msg.step} "
                                   f"is not a valid {msg.encoding} image")
    if len(msg.data) != msg.step * msg.height:
        raise BadFrame("bad_size", f"frame seq {msg.header.seq}: {len(msg.data)} bytes, expected step*height = "
                                   f"{msg.step}*{msg.height} = {msg.step * msg.height}")
    rows = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)[:, : msg.width * channels]
    return rows.reshape(msg.height, msg.width, channels) if channels == 3 else rows


def compressed_to_array(msg: CompressedImage, expected: tuple[int, int] | None = None) -> Frame:
    """Decode a JPEG/PNG frame to H x W x 3 BGR, after reading its size from its header: a frame whose size is not
    ``expected`` (camera_info's), or too large without one, is refused (BadFrame) before it is decoded."""
    size = compressed_size(msg.data, msg.format)
    if size is None:
        raise BadFrame("bad_image", f"frame seq {msg.header.seq}: {msg.format} data ({len(msg.data)} bytes) "
                                    f"does not decode (its header gives no size)")
    if expected is not None and size != expected:
        raise BadFrame("size_mismatch", f"frame seq {msg.header.seq} is {size[0]}x{size[1]} (its header) but "
                                        f"camera_info says {expected[0]}x{expected[1]}")
    if min(size) < 1 or (expected is None and size[0] * size[1] > MAX_PIXELS_UNKNOWN):
        raise BadFrame("bad_size", f"frame seq {msg.header.seq}: {size[0]}x{size[1]} is not a frame this stage "
                                   f"decodes without camera_info")
    img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR) if msg.data else None
    if img is None:
        raise BadFrame("bad_image", f"frame seq {msg.header.seq}: {msg.format} data ({len(msg.data)} bytes) "
                                    f"does not decode")
    return np.asarray(img, dtype=np.uint8)


def image_to_array(msg: RawImage | CompressedImage, expected: tuple[int, int] | None = None) -> Frame:
    """The pixels of an image message: :func:`raw_to_array` (H x W for mono8) or :func:`compressed_to_array`
    (``expected`` is the (width, height) a compressed frame must claim). BadFrame if they cannot be had."""
    return raw_to_array(msg) if isinstance(msg, RawImage) else compressed_to_array(msg, expected)


def image_to_bgr(msg: RawImage | CompressedImage, expected: tuple[int, int] | None = None) -> Frame:
    """:func:`image_to_array` as H x W x 3 BGR (a mono8 frame is expanded)."""
    img = image_to_array(msg, expected)
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), dtype=np.uint8) if img.ndim == 2 else img


def is_mono(msg: RawImage | CompressedImage) -> bool:
    """A mono8 raw frame, or a grayscale compressed one (read from its header)."""
    if isinstance(msg, RawImage):
        return msg.encoding == "mono8"
    return compressed_is_mono(msg.data, msg.format)
