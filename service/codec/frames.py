"""Frames: the four published image messages, decoded for the detector and encoded.

A frame (an ``image`` sample or a ``detect`` query's payload) is one of
``foxglove.RawImage`` / ``foxglove.CompressedImage`` (protobuf) or ``sensor_msgs/msg/Image``
/ ``CompressedImage`` (CDR), named by its Zenoh encoding (:mod:`.wire`): byte for byte
the message an MCAP recording or a ROS 2 topic holds. The sequence number travels in the
attachment, not here. Decoding validates sizes before it allocates.

Host copies (docs/performance.md, "Frame path: host copies"): decoding copies the pixels
only where the encoding needs a conversion (colour order, 16 bits, padded rows). The
image's ``data`` field is viewed in the protobuf bytes (:mod:`.protobuf_view`; the runtime
parses only the small fields) or in the CDR bytes (:class:`.cdr.CdrReader`), and a mono8 or
bgr8 image of packed rows is a read-only view of the payload. Views are only ever taken of
immutable ``bytes``: any other buffer (a ``bytearray``, a transport's memory) is copied
once on entry, so a decoded frame never outlives the memory it shows. Encoding a raw
protobuf frame copies the pixels once, into the payload.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError

from .compressed_image import decode_compressed_image
from .errors import CodecError, ErrorCode, ImageDecodeError
from .messages import (
    RosCompressedImage,
    RosImage,
    decode_compressed_image_cdr,
    decode_image_cdr,
    encode_compressed_image_cdr,
    encode_image_cdr,
)
from .protobuf_view import split_bytes_field
from .raw_image import (
    DEFAULT_MAX_PIXELS,
    RAW_ENCODINGS,
    RawEncoding,
    decode_raw_image,
    raw_encoding,
)
from .wire import (
    COMPRESSED_ENCODING,
    COMPRESSED_SCHEMA,
    RAW_ENCODING,
    RAW_SCHEMA,
    ROS_COMPRESSED_ENCODING,
    ROS_COMPRESSED_SCHEMA,
    ROS_RAW_ENCODING,
    ROS_RAW_SCHEMA,
    frame_schema,
)

#: Field numbers of the pixels in the Foxglove schemas (RawImage.data, CompressedImage.data).
_DATA_FIELD = {RAW_SCHEMA: 6, COMPRESSED_SCHEMA: 2}
_MESSAGE_TYPE: dict[str, Any] = {RAW_SCHEMA: RawImage, COMPRESSED_SCHEMA: CompressedImage}
_SCHEMAS = (RAW_SCHEMA, COMPRESSED_SCHEMA, ROS_RAW_SCHEMA, ROS_COMPRESSED_SCHEMA)

_COMPRESSED_FORMATS = {"png": "png", "jpeg": "jpeg", "jpg": "jpeg"}


@dataclass(frozen=True, eq=False)
class Frame:
    """A decoded camera frame.

    Attributes:
        image: uint8 ``[H, W]`` (mono) or ``[H, W, 3]`` (BGR), C-contiguous.
        frame_id: the message's ``frame_id`` (coordinate frame of the camera).
        sequence: the sender's frame counter (from the attachment), echoed in the keypoints.
        stamp_ns: capture time, nanoseconds since the Unix epoch.
        schema: the message type: ``"foxglove.RawImage"``, ``"foxglove.CompressedImage"``,
            ``"sensor_msgs/msg/Image"`` or ``"sensor_msgs/msg/CompressedImage"``.
        encoding: the image encoding (``"mono8"``, ``"rgb8"``, ``"png"``, ...).
        message: the message bytes exactly as received (what a recording stores); from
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


def encode_raw_frame(
    image: np.ndarray,
    *,
    frame_id: str = "",
    stamp_ns: int = 0,
    encoding: str | None = None,
    cdr: bool = False,
) -> bytes:
    """Serialise an image as a ``foxglove.RawImage`` (or, ``cdr=True``, a
    ``sensor_msgs/msg/Image`` CDR payload): Zenoh encoding :data:`~.wire.RAW_ENCODING`
    (:data:`~.wire.ROS_RAW_ENCODING`).

    Args:
        image: uint8 ``[H, W]`` (mono8), uint8 ``[H, W, 3]`` (BGR) or uint16 ``[H, W]``
            (mono16, little-endian); with ``encoding``, any layout of
            :data:`~spherefast_service.codec.raw_image.RAW_ENCODINGS` (``[H, W]`` for one
            sample per pixel, ``[H, W, C]`` for C), e.g. ``rgb8`` or ``bayer_rggb8``.
        frame_id, stamp_ns: metadata echoed in the keypoints.
        encoding: override of the encoding inferred from the shape and dtype.
        cdr: write the ROS 2 message instead of the Foxglove one.

    Raises:
        CodecError: ``unsupported_encoding`` for other shapes or dtypes.

    Example:
        >>> payload = encode_raw_frame(np.zeros((2, 3), np.uint8), stamp_ns=7)
        >>> decode_frame(payload).stamp_ns, decode_frame(payload).image.shape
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
    pixels = memoryview(data.reshape(-1).view(np.uint8))  # type: ignore[arg-type]
    height, width, step = image.shape[0], image.shape[1], data.strides[0]
    if cdr:
        return encode_image_cdr(
            RosImage(int(stamp_ns), frame_id, height, width, str(enc), False, step, pixels)
        )
    # The message is written in three parts around the pixels, so that they are copied
    # once (into the payload) rather than three times (tobytes, the field, the serialised
    # message). The bytes are the runtime's own: fields in number order (timestamp 1,
    # width 2 .. step 5, data 6, frame_id 7), defaults omitted.
    head = RawImage(width=width, height=height, encoding=str(enc), step=step)
    head.timestamp.FromNanoseconds(int(stamp_ns))
    data_field = _varint_bytes(_DATA_FIELD[RAW_SCHEMA] << 3 | 2) + _varint_bytes(len(pixels))
    return b"".join(
        (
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
    stamp_ns: int = 0,
    quality: int = 95,
    cdr: bool = False,
) -> bytes:
    """Serialise an image (uint8 mono or BGR) as a ``foxglove.CompressedImage`` (or,
    ``cdr=True``, a ``sensor_msgs/msg/CompressedImage`` CDR payload).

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
    if cdr:
        return encode_compressed_image_cdr(
            RosCompressedImage(int(stamp_ns), frame_id, fmt, buf.tobytes())
        )
    msg = CompressedImage(frame_id=frame_id, format=fmt, data=buf.tobytes())
    msg.timestamp.FromNanoseconds(int(stamp_ns))
    return msg.SerializeToString()


def encode_frame(
    image: np.ndarray,
    format: str = "raw",
    *,
    cdr: bool = False,
    frame_id: str = "",
    stamp_ns: int = 0,
    quality: int = 95,
) -> tuple[bytes, str]:
    """``(payload, Zenoh encoding)`` of an image as a frame: ``format`` ``"raw"``
    (:func:`encode_raw_frame`), ``"png"`` or ``"jpeg"`` (:func:`encode_compressed_frame`);
    Foxglove protobuf, or ROS 2 CDR with ``cdr=True``.

    Example:
        >>> encode_frame(np.zeros((2, 3), np.uint8), cdr=True)[1]
        'application/cdr;sensor_msgs/msg/Image'
    """
    if format == "raw":
        payload = encode_raw_frame(image, frame_id=frame_id, stamp_ns=stamp_ns, cdr=cdr)
        return payload, ROS_RAW_ENCODING if cdr else RAW_ENCODING
    payload = encode_compressed_frame(
        image, format, frame_id=frame_id, stamp_ns=stamp_ns, quality=quality, cdr=cdr
    )
    return payload, ROS_COMPRESSED_ENCODING if cdr else COMPRESSED_ENCODING


def decode_frame(
    payload: bytes | bytearray | memoryview,
    encoding: str = RAW_ENCODING,
    *,
    sequence: int = 0,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> Frame:
    """Decode a frame (one of the four image messages) into a detector-ready uint8 image.

    Raw images go through :func:`~spherefast_service.codec.raw_image.decode_raw_image` (every
    encoding a camera driver emits); 16-bit PNGs are scaled to 8 bits (``v >> 8``).

    Args:
        payload: the message bytes, as published on ``spherefast/v1/<camera>/image``.
            ``bytes`` (or a memoryview of ``bytes``) is viewed, never copied: a mono8 or
            bgr8 image of packed rows shares its memory (read-only). Any other buffer is
            copied once first, as its owner may reuse it.
        encoding: the sample's Zenoh encoding (``str(sample.encoding)``), one of
            :data:`~.wire.FRAME_ENCODINGS`.
        sequence: the frame counter to put in the :class:`Frame` (the attachment's).
        max_pixels: largest ``width * height`` accepted, checked before decoding.

    Raises:
        CodecError: ``bad_frame`` (malformed), ``unsupported_encoding`` (an encoding or
            image encoding not read) or ``too_large``.
    """
    return decode_image_message(
        frame_schema(encoding), _immutable(payload), sequence=sequence, max_pixels=max_pixels
    )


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
    """Decode a serialised image message of a known type (e.g. an MCAP record's data)
    without copying its pixels.

    The ``data`` field is viewed in ``message``: the protobuf runtime parses the other
    fields (:mod:`.protobuf_view`), the CDR reader views the sequence. The result may
    share memory with ``message``, which must therefore be immutable (``bytes`` or a view
    of it).

    Args:
        schema: ``foxglove.RawImage``, ``foxglove.CompressedImage``,
            ``sensor_msgs/msg/Image`` or ``sensor_msgs/msg/CompressedImage``.
        message: the serialised message.
        sequence: the frame counter to put in the :class:`Frame`.
        max_pixels: largest ``width * height`` accepted, checked before decoding.

    Raises:
        ImageDecodeError: ``bad-message`` (code ``bad_frame``) if the message does not
            parse, and the raw and compressed decoders' errors.
        CodecError: ``unsupported_encoding`` for a schema other than the four image types.

    Example:
        >>> message = encode_raw_frame(np.eye(2, dtype=np.uint8) * 9)
        >>> decode_image_message(RAW_SCHEMA, message).image.tolist()
        [[9, 0], [0, 9]]
    """
    if schema not in _SCHEMAS:
        raise CodecError(ErrorCode.UNSUPPORTED_ENCODING, f"schema {schema!r} is not an image")
    if schema == ROS_RAW_SCHEMA:
        ros = decode_image_cdr(message)
        image = decode_raw_image(
            ros.data,
            width=ros.width,
            height=ros.height,
            encoding=ros.encoding,
            step=ros.step,
            is_bigendian=ros.is_bigendian,
            max_pixels=max_pixels,
        )
        stamp_ns, frame_id, encoding = ros.stamp_ns, ros.frame_id, ros.encoding
    elif schema == ROS_COMPRESSED_SCHEMA:
        comp = decode_compressed_image_cdr(message)
        image, encoding = decode_compressed_image(comp.data, comp.format, max_pixels=max_pixels)
        stamp_ns, frame_id = comp.stamp_ns, comp.frame_id
    else:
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
        stamp_ns, frame_id = msg.timestamp.ToNanoseconds(), msg.frame_id
    return Frame(
        image=image,
        frame_id=frame_id,
        sequence=sequence,
        stamp_ns=stamp_ns,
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
