"""The one decoder of compressed images (PNG, JPEG, WebP), for the wire and for MCAP.

Foxglove's ``CompressedImage`` and ROS's ``sensor_msgs/CompressedImage`` both carry a
``format`` string: Foxglove's ``"png"`` / ``"jpeg"``, ROS's ``"bgr8; jpeg compressed
bgr8"`` style, or nothing (the bytes are sniffed). OpenCV allocates what a header claims
before it decodes, so the size is read from the header first and checked against the
pixel limit: a few bytes cannot claim gigapixels. ``compressedDepth`` and video codecs
are refused with :class:`~spherefast_service.codec.ImageDecodeError` (reason
``unknown-format``).
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from .errors import CodecError, ErrorCode, ImageDecodeError
from .raw_image import DEFAULT_MAX_PIXELS

#: Format-string keywords -> the format they name (first match wins).
_FORMAT_WORDS = (("png", "png"), ("jpeg", "jpeg"), ("jpg", "jpeg"), ("webp", "webp"))
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def compressed_format(fmt: str, data: bytes | bytearray | memoryview) -> str:
    """``"png"``, ``"jpeg"`` or ``"webp"`` from a message's format string (sniffed from
    the bytes when the string is empty).

    Raises:
        ImageDecodeError: ``unknown-format`` (``compressedDepth``, ``h264``, ...).
    """
    low = fmt.strip().lower()
    if "compresseddepth" not in low:
        for word, name in _FORMAT_WORDS:
            if word in low:
                return name
        if not low:
            head = bytes(data[:12])
            if head.startswith(b"\x89PNG"):
                return "png"
            if head[:2] == b"\xff\xd8":
                return "jpeg"
            if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
                return "webp"
    raise ImageDecodeError("unknown-format", f"unsupported compressed format {fmt!r}")


def decode_compressed_image(
    data: bytes | bytearray | memoryview, fmt: str, *, max_pixels: int = DEFAULT_MAX_PIXELS
) -> tuple[np.ndarray, str]:
    """Decode a compressed image to ``uint8`` ``[H, W]`` or ``[H, W, 3]`` BGR.

    Returns:
        ``(image, format)`` with ``format`` one of ``"png"``, ``"jpeg"``, ``"webp"``.

    Raises:
        ImageDecodeError: ``unknown-format``, ``too-large`` (the header claims more than
            ``max_pixels``), ``bad-size`` or ``undecodable`` (a header that is missing,
            truncated or lies, or bytes OpenCV cannot decode).

    Example:
        >>> ok, png = cv2.imencode(".png", np.full((2, 3), 7, np.uint8))
        >>> image, kind = decode_compressed_image(png.tobytes(), "mono8; png compressed")
        >>> image.shape, kind
        ((2, 3), 'png')
    """
    kind = compressed_format(fmt, data)
    try:
        width, height = compressed_size_wh(data, kind)
    except CodecError as exc:
        raise ImageDecodeError("undecodable", f"{fmt or kind}: {exc.message}") from exc
    if width <= 0 or height <= 0:
        raise ImageDecodeError("bad-size", f"{kind} image size {width}x{height} is empty")
    if width * height > max_pixels:
        raise ImageDecodeError(
            "too-large", f"{kind} image is {width}x{height}, more than {max_pixels} pixels"
        )
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.shape[:2] != (height, width):
        raise ImageDecodeError("undecodable", f"{kind} data of {width}x{height} does not decode")
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.dtype != np.uint8:
        raise ImageDecodeError("unknown-format", f"{kind} pixels are {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    elif image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    return np.ascontiguousarray(image), kind


def compressed_size_wh(data: bytes | bytearray | memoryview, fmt: str) -> tuple[int, int]:
    """Width and height from a PNG, JPEG or WebP header, without decoding the pixels.

    Raises:
        CodecError: ``bad_frame`` if the header is missing, truncated or of the other format.
    """
    if fmt == "png":
        if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR" or len(data) < 24:
            raise CodecError(ErrorCode.BAD_FRAME, "format is png but the data has no PNG header")
        _check_png_chunks(data)
        return struct.unpack(">II", data[16:24])
    if fmt == "webp":
        return _webp_size_wh(data)
    if data[:2] != b"\xff\xd8":
        raise CodecError(ErrorCode.BAD_FRAME, "format is jpeg but the data has no JPEG header")
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise CodecError(ErrorCode.BAD_FRAME, f"JPEG marker expected at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _JPEG_SOF and i + 9 <= len(data):
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return width, height
        if marker == 0xDA:
            break
        if 0xD0 <= marker <= 0xD8 or marker == 0x01:
            i += 2
            continue
        i += 2 + struct.unpack(">H", data[i + 2 : i + 4])[0]
    raise CodecError(ErrorCode.BAD_FRAME, "JPEG data has no frame header (SOF) before its scan")


def _check_png_chunks(data: bytes | bytearray | memoryview) -> None:
    """Refuse a PNG whose chunk lengths run past its end.

    OpenCV allocates a chunk's claimed length before reading it: a 128-byte PNG with a
    chunk claiming 2^31 bytes made ``cv2.imdecode`` allocate 2 GiB (found by fuzzing).
    """
    i = 8
    while i + 8 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, i)
        if length > len(data) - i - 12:
            raise CodecError(
                ErrorCode.BAD_FRAME,
                f"PNG chunk {kind!r} at byte {i} claims {length} bytes, "
                f"{max(0, len(data) - i - 12)} follow",
            )
        if kind == b"IEND":
            return
        i += 12 + length


def _webp_size_wh(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """Width and height from a WebP file's first chunk (VP8, VP8L or VP8X)."""
    head = bytes(data[:30])
    if len(head) < 30 or head[:4] != b"RIFF" or head[8:12] != b"WEBP":
        raise CodecError(ErrorCode.BAD_FRAME, "format is webp but the data has no WebP header")
    chunk = head[12:16]
    if chunk == b"VP8X":
        w = int.from_bytes(head[24:27], "little") + 1
        h = int.from_bytes(head[27:30], "little") + 1
        return w, h
    if chunk == b"VP8L" and head[20] == 0x2F:
        bits = int.from_bytes(head[21:25], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8 " and head[23:26] == b"\x9d\x01\x2a":
        w, h = struct.unpack("<HH", head[26:30])
        return w & 0x3FFF, h & 0x3FFF
    raise CodecError(ErrorCode.BAD_FRAME, f"WebP chunk {chunk!r} has no readable frame size")
