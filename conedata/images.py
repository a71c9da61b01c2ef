"""Image bytes: the size from a JPEG or PNG header, and a decode that refuses what a release
must not hold (truncated, not an image, too large)."""

from __future__ import annotations

import struct

import cv2
import numpy as np

MIN_SIDE = 10  # Ultralytics and RektNet both drop crops under 10 px
MAX_SIDE = 4096  # crops are 20-300 px; a bigger "crop" is a frame or a decompression bomb
MAX_BYTES = 20 * 1024 * 1024


class BadImage(ValueError):
    """Bytes that are no usable image: `reason` is the validation reason, the message says why."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG or PNG header without decoding; None if not found."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        return struct.unpack(">II", data[16:24])
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        length = struct.unpack(">H", data[i + 2:i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        i += 2 + length
    return None


def is_complete(data: bytes) -> bool:
    """A JPEG ends with EOI and a PNG with IEND; libjpeg would silently grey-fill the rest."""
    tail = data.rstrip(b"\x00")
    if data[:2] == b"\xff\xd8":
        return tail.endswith(b"\xff\xd9")
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return b"IEND" in tail[-12:]
    return True


def decode(data: bytes) -> np.ndarray:
    """Decode to a BGR uint8 array; BadImage for truncated, non-image and oversized bytes."""
    if len(data) > MAX_BYTES:
        raise BadImage("image_too_large", f"{len(data)} bytes")
    size = image_size(data)
    if size and max(size) > MAX_SIDE:
        raise BadImage("image_too_large", f"{size[0]}x{size[1]} px")
    if not is_complete(data):
        raise BadImage("undecodable_image", "truncated: the file ends before the image does")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        head = data[:16]
        raise BadImage("undecodable_image", f"not a decodable image (starts {head!r})")
    if max(img.shape[:2]) > MAX_SIDE:
        raise BadImage("image_too_large", f"{img.shape[1]}x{img.shape[0]} px")
    return img
