"""Wire codecs of the detection service: pure ``bytes <-> arrays`` functions, no I/O.

Three payloads travel on the Zenoh key expressions (the byte layouts are documented in
docs/wire-format.md):

* **frames**: a 16-byte envelope (magic ``SFFR``, version, kind, sequence number) followed
  by a Foxglove ``foxglove.RawImage`` or ``foxglove.CompressedImage`` protobuf message,
  byte for byte the message an MCAP recording holds (decoded without copying the pixels:
  :func:`decode_frame`, or :func:`decode_image_message` for a record without envelope);
* **keypoints**: ``SFKP``, a little-endian binary header, the frame id, the detector
  settings as JSON, then ``N x 6`` float32 ``(x, y, bx, by, bz, score)``;
* **error replies**: a small JSON object ``{"code": ..., "message": ...}``.

Every decoder validates its input before it allocates for it and raises
:class:`CodecError` with a machine-readable :class:`ErrorCode` (an image that does not
decode: :class:`ImageDecodeError`, which also carries a skip ``reason``). Raw pixels of
every encoding go through the one decoder, :func:`decode_raw_image`.
"""

from .compressed_image import compressed_format, compressed_size_wh, decode_compressed_image
from .errors import CodecError, ErrorCode, ImageDecodeError, decode_error, encode_error
from .frames import (
    COMPRESSED_SCHEMA,
    RAW_SCHEMA,
    Frame,
    decode_frame,
    decode_image_message,
    encode_compressed_frame,
    encode_raw_frame,
    split_frame,
    wrap_frame_message,
)
from .keypoints import (
    KEYPOINT_FIELDS,
    TIMING_FIELDS,
    KeypointsMessage,
    decode_keypoints,
    encode_keypoints,
)
from .raw_image import DEFAULT_MAX_PIXELS, RAW_ENCODINGS, decode_raw_image

__all__ = [
    "COMPRESSED_SCHEMA",
    "DEFAULT_MAX_PIXELS",
    "KEYPOINT_FIELDS",
    "RAW_ENCODINGS",
    "RAW_SCHEMA",
    "TIMING_FIELDS",
    "CodecError",
    "ErrorCode",
    "Frame",
    "ImageDecodeError",
    "KeypointsMessage",
    "compressed_format",
    "compressed_size_wh",
    "decode_compressed_image",
    "decode_error",
    "decode_frame",
    "decode_image_message",
    "decode_keypoints",
    "decode_raw_image",
    "encode_compressed_frame",
    "encode_error",
    "encode_keypoints",
    "encode_raw_frame",
    "split_frame",
    "wrap_frame_message",
]
