"""Frame codec: an ``SFFR`` envelope around a Foxglove RawImage/CompressedImage protobuf.

Envelope (16 bytes, little-endian): magic ``SFFR``, version u16, kind u8 (1 = raw,
2 = compressed), reserved u8, sequence u64; then the protobuf message, byte for byte what an
MCAP recording of the frame holds. Decoding validates sizes before it allocates.

Host copies (docs/performance.md, "Frame path: host copies"): decoding copies the pixels
only where the encoding needs a conversion (colour order, 16 bits, padded rows). The
envelope is split with a memoryview, the image's ``data`` field is viewed in the protobuf
bytes (:mod:`.protobuf_view`; the runtime parses only the small fields), and a mono8 or
bgr8 image of packed rows is a read-only view of the payload. Views are
only ever taken of immutable ``bytes``: any other buffer (a ``bytearray``, a transport's
memory) is copied once on entry, so a decoded frame never outlives the memory it shows.
Encoding a raw frame copies the pixels once, into the payload.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError

from .compressed_image import decode_compressed_image
from .errors import CodecError, ErrorCode, ImageDecodeError
from .protobuf_view import split_bytes_field
from .raw_image import (
    DEFAULT_MAX_PIXELS,
    RAW_ENCODINGS,
    RawEncoding,
    decode_raw_image,
    raw_encoding,
)

FRAME_MAGIC = b"SFFR"
FRAME_VERSION = 1
_FRAME_HEADER = struct.Struct("<4sHBBQ")  # magic, version, kind, reserved, sequence
RAW_SCHEMA = "foxglove.RawImage"
COMPRESSED_SCHEMA = "foxglove.CompressedImage"
_KIND_TO_SCHEMA = {1: RAW_SCHEMA, 2: COMPRESSED_SCHEMA}
_SCHEMA_TO_KIND = {v: k for k, v in _KIND_TO_SCHEMA.items()}

#: Field numbers of the pixels in the Foxglove schemas (RawImage.data, CompressedImage.data).
_DATA_FIELD = {RAW_SCHEMA: 6, COMPRESSED_SCHEMA: 2}
_MESSAGE_TYPE: dict[str, Any] = {RAW_SCHEMA: RawImage, COMPRESSED_SCHEMA: CompressedImage}

_COMPRESSED_FORMATS = {"png": "png", "jpeg": "jpeg", "jpg": "jpeg"}


@dataclass(frozen=True, eq=False)
class Frame:
    """A decoded camera frame.

    Attributes:
        image: uint8 ``[H, W]`` (mono) or ``[H, W, 3]`` (BGR), C-contiguous.
        frame_id: the Foxglove ``frame_id`` (coordinate frame of the camera).
        sequence: the sender's frame counter, echoed in the keypoints.
        stamp_ns: capture time, nanoseconds since the Unix epoch.
        schema: ``"foxglove.RawImage"`` or ``"foxglove.CompressedImage"``.
        encoding: the wire encoding (``"mono8"``, ``"rgb8"``, ``"png"``, ...).
        message: the protobuf bytes exactly as received (what a recording stores); from
            :func:`decode_frame`, a read-only view of immutable payload bytes
            (``bytes(frame.message)`` for a copy).
    """

    image: np.ndarray = field(repr=False)
    frame_id: str = ""
    sequence: int = 0
    stamp_ns: int = 0
    schema: str = RAW_SCHEMA
    encoding: str = "mono8"
    message: bytes | memoryview = field(default=b"", repr=False)


def wrap_frame_message(
    schema: str, message: bytes | bytearray | memoryview, *, sequence: int = 0
) -> bytes:
    """Put the envelope in front of serialised Foxglove image bytes (e.g. from an MCAP file).

    Raises:
        CodecError: ``unsupported_encoding`` for a schema other than the two image types,
            ``bad_frame`` for a sequence number outside u64.
    """
    kind = _SCHEMA_TO_KIND.get(schema)
    if kind is None:
        raise CodecError(ErrorCode.UNSUPPORTED_ENCODING, f"schema {schema!r} is not an image")
    if not 0 <= sequence < 1 << 64:
        raise CodecError(ErrorCode.BAD_FRAME, f"sequence {sequence} does not fit in u64")
    return b"".join((_FRAME_HEADER.pack(FRAME_MAGIC, FRAME_VERSION, kind, 0, sequence), message))


def split_frame(payload: bytes | bytearray | memoryview) -> tuple[str, int, memoryview]:
    """Read the envelope: ``(schema, sequence, protobuf message)``, nothing decoded or copied.

    The message is a read-only view of ``payload`` (``bytes(message)`` for a copy): it is
    only as stable as ``payload`` is.

    Raises:
        CodecError: ``bad_frame`` for a short payload, wrong magic or unknown kind.
    """
    if len(payload) < _FRAME_HEADER.size:
        raise CodecError(ErrorCode.BAD_FRAME, f"frame payload is {len(payload)} bytes, too short")
    magic, version, kind, _, sequence = _FRAME_HEADER.unpack_from(payload)
    if magic != FRAME_MAGIC:
        raise CodecError(ErrorCode.BAD_FRAME, f"frame magic is {magic!r}, expected {FRAME_MAGIC!r}")
    if version != FRAME_VERSION:
        raise CodecError(
            ErrorCode.BAD_FRAME, f"frame version is {version}, this build reads {FRAME_VERSION}"
        )
    if kind not in _KIND_TO_SCHEMA:
        raise CodecError(
            ErrorCode.BAD_FRAME, f"frame kind {kind} is neither raw (1) nor compressed (2)"
        )
    return _KIND_TO_SCHEMA[kind], sequence, memoryview(payload).toreadonly()[_FRAME_HEADER.size :]


def encode_raw_frame(
    image: np.ndarray,
    *,
    frame_id: str = "",
    sequence: int = 0,
    stamp_ns: int = 0,
    encoding: str | None = None,
) -> bytes:
    """Serialise an image as an enveloped ``foxglove.RawImage``.

    Args:
        image: uint8 ``[H, W]`` (mono8), uint8 ``[H, W, 3]`` (BGR) or uint16 ``[H, W]``
            (mono16, little-endian); with ``encoding``, any layout of
            :data:`~spherefast_service.codec.raw_image.RAW_ENCODINGS` (``[H, W]`` for one sample per
            pixel, ``[H, W, C]`` for C), e.g. ``rgb8`` or ``bayer_rggb8``.
        frame_id, sequence, stamp_ns: metadata echoed in the keypoints.
        encoding: override of the encoding inferred from the shape and dtype.

    Raises:
        CodecError: ``unsupported_encoding`` for other shapes or dtypes.

    Example:
        >>> payload = encode_raw_frame(np.zeros((2, 3), np.uint8), sequence=7)
        >>> decode_frame(payload).sequence, decode_frame(payload).image.shape
        (7, (2, 3))
    """
    image = np.asarray(image)
    inferred = {(2, "uint8"): "mono8", (3, "uint8"): "bgr8", (2, "uint16"): "mono16"}
    enc = encoding or inferred.get((image.ndim, image.dtype.name))
    layout = raw_encoding(enc) if enc and enc.lower() in RAW_ENCODINGS else None
    if layout is None or not _fits(image, layout):
        raise CodecError(
            ErrorCode.UNSUPPORTED_ENCODING,
            f"cannot send a {image.dtype} image of shape {image.shape} as {enc or 'raw'}",
        )
    data = np.ascontiguousarray(image, dtype="<" + layout.dtype)
    # The message is written in three parts around the pixels, so that they are copied
    # once (into the payload) rather than four times (tobytes, the field, the serialised
    # message, the envelope). The bytes are the runtime's own: fields in number order
    # (timestamp 1, width 2 .. step 5, data 6, frame_id 7), defaults omitted.
    if not 0 <= sequence < 1 << 64:
        raise CodecError(ErrorCode.BAD_FRAME, f"sequence {sequence} does not fit in u64")
    head = RawImage(
        width=image.shape[1], height=image.shape[0], encoding=str(enc), step=data.strides[0]
    )
    head.timestamp.FromNanoseconds(int(stamp_ns))
    pixels = memoryview(data.reshape(-1).view(np.uint8))  # type: ignore[arg-type]
    data_field = _varint_bytes(_DATA_FIELD[RAW_SCHEMA] << 3 | 2) + _varint_bytes(len(pixels))
    kind = _SCHEMA_TO_KIND[RAW_SCHEMA]
    envelope = _FRAME_HEADER.pack(FRAME_MAGIC, FRAME_VERSION, kind, 0, sequence)
    return b"".join(
        (
            envelope,
            head.SerializeToString(),
            data_field if len(pixels) else b"",  # an empty field is omitted, as by the runtime
            pixels,
            RawImage(frame_id=frame_id).SerializeToString(),
        )
    )


def _varint_bytes(value: int) -> bytes:
    out = bytearray()
    while value >= 0x80:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _fits(image: np.ndarray, layout: RawEncoding) -> bool:
    """Whether ``image``'s shape and dtype are ``layout``'s (the bytes need no conversion)."""
    sample = np.dtype(layout.dtype)
    if (image.dtype.kind, image.dtype.itemsize) != (sample.kind, sample.itemsize):
        return False
    return image.ndim == 2 if layout.samples == 1 else image.shape[2:] == (layout.samples,)


def encode_compressed_frame(
    image: np.ndarray,
    format: str = "png",
    *,
    frame_id: str = "",
    sequence: int = 0,
    stamp_ns: int = 0,
    quality: int = 95,
) -> bytes:
    """Serialise an image (uint8 mono or BGR) as an enveloped ``foxglove.CompressedImage``.

    Raises:
        CodecError: ``unsupported_encoding`` for a format other than png/jpeg, or an
            image OpenCV cannot encode.
    """
    fmt = _COMPRESSED_FORMATS.get(format.lower())
    if fmt is None:
        raise CodecError(ErrorCode.UNSUPPORTED_ENCODING, f"format {format!r} is not png or jpeg")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpeg" else []
    ok, buf = cv2.imencode("." + fmt, np.asarray(image), params)
    if not ok:
        raise CodecError(
            ErrorCode.UNSUPPORTED_ENCODING, f"OpenCV cannot encode this image as {fmt}"
        )
    msg = CompressedImage(frame_id=frame_id, format=fmt, data=buf.tobytes())
    msg.timestamp.FromNanoseconds(int(stamp_ns))
    return wrap_frame_message(COMPRESSED_SCHEMA, msg.SerializeToString(), sequence=sequence)


def decode_frame(
    payload: bytes | bytearray | memoryview, *, max_pixels: int = DEFAULT_MAX_PIXELS
) -> Frame:
    """Decode an enveloped Foxglove image into a detector-ready uint8 image.

    Raw images go through :func:`~spherefast_service.codec.raw_image.decode_raw_image` (every
    encoding a camera driver emits); 16-bit PNGs are scaled to 8 bits (``v >> 8``).

    Args:
        payload: envelope + protobuf bytes, as published on ``spherefast/<camera>/image``.
            ``bytes`` (or a memoryview of ``bytes``) is viewed, never copied: a mono8 or
            bgr8 image of packed rows shares its memory (read-only). Any other buffer is
            copied once first, as its owner may reuse it.
        max_pixels: largest ``width * height`` accepted, checked before decoding.

    Raises:
        CodecError: ``bad_frame`` (malformed), ``unsupported_encoding`` or ``too_large``.
    """
    schema, sequence, message = split_frame(_immutable(payload))
    return decode_image_message(schema, message, sequence=sequence, max_pixels=max_pixels)


def _immutable(buf: bytes | bytearray | memoryview) -> bytes | memoryview:
    """``buf`` if its memory can never change (``bytes`` or a view of it), else a copy."""
    if isinstance(buf, bytes):
        return buf
    if isinstance(buf, memoryview) and isinstance(buf.obj, bytes):
        return buf
    return bytes(buf)


def decode_image_message(
    schema: str,
    message: bytes | memoryview,
    *,
    sequence: int = 0,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> Frame:
    """Decode a serialised ``foxglove.RawImage`` / ``foxglove.CompressedImage`` (no envelope:
    e.g. an MCAP record's data) without copying its pixels.

    The ``data`` field is viewed in ``message`` (:mod:`.protobuf_view`); the runtime
    parses the other fields. The result may share memory with ``message``, which must
    therefore be immutable (``bytes`` or a view of it).

    Args:
        schema: :data:`RAW_SCHEMA` or :data:`COMPRESSED_SCHEMA`.
        message: the protobuf bytes.
        sequence: the frame counter to put in the :class:`Frame`.
        max_pixels: largest ``width * height`` accepted, checked before decoding.

    Raises:
        ImageDecodeError: ``bad-message`` (code ``bad_frame``) if the protobuf does not
            parse, and the raw and compressed decoders' errors.
        CodecError: ``unsupported_encoding`` for a schema other than the two image types.

    Example:
        >>> _, _, message = split_frame(encode_raw_frame(np.eye(2, dtype=np.uint8) * 9))
        >>> decode_image_message(RAW_SCHEMA, message).image.tolist()
        [[9, 0], [0, 9]]
    """
    if schema not in _MESSAGE_TYPE:
        raise CodecError(ErrorCode.UNSUPPORTED_ENCODING, f"schema {schema!r} is not an image")
    msg, data = _parse(schema, memoryview(message))
    if schema == RAW_SCHEMA:
        image = decode_raw_image(
            data,
            width=msg.width,
            height=msg.height,
            encoding=msg.encoding,
            step=msg.step,
            max_pixels=max_pixels,
        )
        encoding = msg.encoding
    else:
        image, encoding = decode_compressed_image(data, msg.format, max_pixels=max_pixels)
    return Frame(
        image=image,
        frame_id=msg.frame_id,
        sequence=sequence,
        stamp_ns=msg.timestamp.ToNanoseconds(),
        schema=schema,
        encoding=encoding,
        message=message,
    )


def _parse(schema: str, message: memoryview) -> tuple[Any, memoryview]:
    """(the message parsed without its pixels, a view of the pixels)."""
    split = split_bytes_field(message, _DATA_FIELD[schema])
    try:
        if split is None:  # unusual framing: the runtime decides, as it always did
            msg = _MESSAGE_TYPE[schema].FromString(message)
            return msg, memoryview(msg.data)
        rest, data = split
        return _MESSAGE_TYPE[schema].FromString(rest), data
    except DecodeError as exc:
        raise ImageDecodeError("bad-message", f"{schema} protobuf does not parse: {exc}") from exc


def _check_pixels(width: int, height: int, max_pixels: int) -> None:
    if width <= 0 or height <= 0:
        raise CodecError(ErrorCode.BAD_FRAME, f"image size {width}x{height} is empty")
    if width * height > max_pixels:
        raise CodecError(
            ErrorCode.TOO_LARGE, f"image is {width}x{height}, more than {max_pixels} pixels"
        )
