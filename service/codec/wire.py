"""The service's Zenoh wire: encodings, the attachment, and keypoints replies as bytes.

Every payload on ``spherefast/v1/...`` is a published message with its Zenoh encoding set
(docs/wire-format.md): ``<mime>;<schema>``, e.g. ``application/protobuf;foxglove.RawImage``
or ``application/cdr;sensor_msgs/msg/Image``; JSON (``application/json``) for ``info`` and
error replies. This module is Zenoh-free: encodings are the strings
``str(zenoh.Encoding)`` gives and takes.

The **attachment** of a frame (an ``image`` sample or a ``detect`` query) carries what the
image messages have no field for; replies and ``keypoints`` samples echo it. 24 bytes,
little-endian: ``u64 sequence, i64 source timestamp (ns since the Unix epoch), u64 request
id`` (:class:`WireAttachment`). That is also the zenoh-ext serialisation of the tuple
``(u64, i64, u64)``, so ``zenoh.ext.z_deserialize`` reads it; readers ignore bytes after
the 24th (a later minor version's additions).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from .errors import CodecError, ErrorCode
from .messages import (
    KeypointsMessage,
    decode_keypoints_cdr,
    decode_keypoints_proto,
    encode_keypoints_cdr,
    encode_keypoints_proto,
)

PROTOBUF = "application/protobuf"
CDR = "application/cdr"
JSON_ENCODING = "application/json"

RAW_SCHEMA = "foxglove.RawImage"
COMPRESSED_SCHEMA = "foxglove.CompressedImage"
ROS_RAW_SCHEMA = "sensor_msgs/msg/Image"
ROS_COMPRESSED_SCHEMA = "sensor_msgs/msg/CompressedImage"

RAW_ENCODING = f"{PROTOBUF};{RAW_SCHEMA}"
COMPRESSED_ENCODING = f"{PROTOBUF};{COMPRESSED_SCHEMA}"
ROS_RAW_ENCODING = f"{CDR};{ROS_RAW_SCHEMA}"
ROS_COMPRESSED_ENCODING = f"{CDR};{ROS_COMPRESSED_SCHEMA}"
#: The encodings a frame may have (``image`` samples, ``detect`` query payloads).
FRAME_ENCODINGS = (RAW_ENCODING, COMPRESSED_ENCODING, ROS_RAW_ENCODING, ROS_COMPRESSED_ENCODING)

#: ROS 1 style type names some bridges write, taken as the ROS 2 ones.
_SCHEMA_ALIASES = {
    "sensor_msgs/Image": ROS_RAW_SCHEMA,
    "sensor_msgs/CompressedImage": ROS_COMPRESSED_SCHEMA,
}

KEYPOINTS_ENCODING = f"{PROTOBUF};spherefast.v1.Keypoints"
KEYPOINTS_CDR_ENCODING = f"{CDR};spherefast_msgs/msg/Keypoints"
ANNOTATIONS_ENCODING = f"{PROTOBUF};foxglove.ImageAnnotations"

#: The ``detect`` selector parameter that picks the reply's message family
#: (``protobuf`` or ``cdr``; default: the frame's).
REPLY_PARAMETER = "reply"
REPLY_FAMILIES = {"protobuf": PROTOBUF, "cdr": CDR}

_ATTACHMENT = struct.Struct("<QqQ")
#: Size of the attachment this version writes; readers take any longer one.
ATTACHMENT_SIZE = _ATTACHMENT.size


def split_encoding(encoding: str) -> tuple[str, str]:
    """``(mime type, schema)`` of an encoding's text (schema ``""`` when it has none).

    Example:
        >>> split_encoding("application/cdr;sensor_msgs/msg/Image")
        ('application/cdr', 'sensor_msgs/msg/Image')
    """
    mime, _, schema = str(encoding).partition(";")
    return mime.strip(), schema.strip()


def frame_schema(encoding: str) -> str:
    """The image schema of a frame's encoding: one of the four image types.

    ``sensor_msgs/Image`` (without ``msg/``) is taken as ``sensor_msgs/msg/Image``.

    Raises:
        CodecError: ``unsupported_encoding`` for any other encoding (naming the four).
    """
    mime, schema = split_encoding(encoding)
    schema = _SCHEMA_ALIASES.get(schema, schema)
    full = f"{mime};{schema}"
    if full not in FRAME_ENCODINGS:
        raise CodecError(
            ErrorCode.UNSUPPORTED_ENCODING,
            f"a frame's encoding is {encoding or 'not set'!r}; expected one of "
            f"{', '.join(FRAME_ENCODINGS)}",
        )
    return schema


@dataclass(frozen=True)
class WireAttachment:
    """The attachment of frames, replies and keypoints samples (see the module docstring).

    Attributes:
        sequence: the sender's frame counter (echoed as the keypoints' ``sequence``).
        stamp_ns: when the sender sent the frame, ns since the Unix epoch (0: not given).
        request_id: the sender's request counter (0 on the stream path).

    Example:
        >>> WireAttachment(7, 5, 1).encode().hex()
        '070000000000000005000000000000000100000000000000'
        >>> WireAttachment.decode(WireAttachment(7, 5, 1).encode()).sequence
        7
    """

    sequence: int = 0
    stamp_ns: int = 0
    request_id: int = 0

    def encode(self) -> bytes:
        """The 24 bytes.

        Raises:
            CodecError: ``bad_request`` for a value outside its integer type.
        """
        try:
            return _ATTACHMENT.pack(self.sequence, self.stamp_ns, self.request_id)
        except struct.error as exc:
            raise CodecError(
                ErrorCode.BAD_REQUEST, f"attachment field out of range: {exc}"
            ) from exc

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview | None) -> WireAttachment:
        """Read an attachment; ``None`` (no attachment) gives zeros.

        Raises:
            CodecError: ``bad_request`` for fewer than 24 bytes.
        """
        if data is None:
            return cls()
        if len(data) < _ATTACHMENT.size:
            raise CodecError(
                ErrorCode.BAD_REQUEST,
                f"attachment is {len(data)} bytes; it is u64 sequence, i64 stamp_ns, "
                f"u64 request_id ({_ATTACHMENT.size} bytes, little-endian)",
            )
        return cls(*_ATTACHMENT.unpack_from(bytes(data[: _ATTACHMENT.size])))


def reply_family(parameter: str | None, frame_encoding: str) -> str:
    """The mime type of a ``detect`` reply: the ``reply`` parameter's family if given,
    else CDR for a CDR frame and protobuf otherwise.

    Raises:
        CodecError: ``bad_request`` for a ``reply`` value other than protobuf or cdr.
    """
    if parameter is None:
        return CDR if split_encoding(frame_encoding)[0] == CDR else PROTOBUF
    family = REPLY_FAMILIES.get(parameter.strip().lower())
    if family is None:
        raise CodecError(
            ErrorCode.BAD_REQUEST,
            f"{REPLY_PARAMETER}={parameter!r}: expected one of {', '.join(REPLY_FAMILIES)}",
        )
    return family


def encode_keypoints(msg: KeypointsMessage, family: str = PROTOBUF) -> tuple[bytes, str]:
    """``(payload, encoding)`` of a keypoints message: ``spherefast.v1.Keypoints``
    (``family`` protobuf) or ``spherefast_msgs/msg/Keypoints`` CDR (``family`` cdr)."""
    if family == CDR:
        return encode_keypoints_cdr(msg), KEYPOINTS_CDR_ENCODING
    return encode_keypoints_proto(msg), KEYPOINTS_ENCODING


def decode_keypoints(
    payload: bytes | bytearray | memoryview, encoding: str = KEYPOINTS_ENCODING
) -> KeypointsMessage:
    """Decode a keypoints payload of either encoding (a reply or a ``keypoints`` sample).

    Raises:
        CodecError: ``bad_keypoints`` for another encoding or bytes that do not decode.
    """
    mime, schema = split_encoding(encoding)
    if (mime, schema) == split_encoding(KEYPOINTS_ENCODING):
        return decode_keypoints_proto(payload)
    if (mime, schema) == split_encoding(KEYPOINTS_CDR_ENCODING):
        return decode_keypoints_cdr(payload)
    raise CodecError(
        ErrorCode.BAD_KEYPOINTS,
        f"keypoints encoding is {encoding!r}, expected {KEYPOINTS_ENCODING} or "
        f"{KEYPOINTS_CDR_ENCODING}",
    )
