"""Wire codecs of the detection service: pure ``bytes <-> values`` functions, no I/O.

Every payload on the service's keys is a published message with its Zenoh encoding set
(docs/wire-format.md):

* **frames** (:mod:`.frames`): ``foxglove.RawImage`` / ``foxglove.CompressedImage``
  (protobuf) or ``sensor_msgs/msg/Image`` / ``CompressedImage`` (CDR), decoded without
  copying the pixels (:func:`decode_frame`; :func:`encode_frame` for clients);
* **keypoints** (:mod:`.messages`): ``spherefast.v1.Keypoints`` (protobuf) or
  ``spherefast_msgs/msg/Keypoints`` (CDR), one :class:`KeypointsMessage` value either way
  (:func:`encode_keypoints`, :func:`decode_keypoints` pick by encoding);
* **the attachment** (:mod:`.wire`): sequence, source timestamp, request id;
* **error replies**: a small JSON object ``{"code": ..., "message": ...}``.

Every decoder validates its input before it allocates for it and raises
:class:`CodecError` with a machine-readable :class:`ErrorCode` (an image that does not
decode: :class:`ImageDecodeError`, which also carries a skip ``reason``). Raw pixels of
every encoding go through the one decoder, :func:`decode_raw_image`.
"""

from .compressed_image import compressed_format, compressed_size_wh, decode_compressed_image
from .errors import CodecError, ErrorCode, ImageDecodeError, decode_error, encode_error
from .frames import (
    Frame,
    decode_frame,
    decode_image_message,
    encode_compressed_frame,
    encode_frame,
    encode_raw_frame,
)
from .messages import TIMING_FIELDS, KeypointsMessage, keypoints_message
from .raw_image import DEFAULT_MAX_PIXELS, RAW_ENCODINGS, decode_raw_image
from .wire import (
    ANNOTATIONS_ENCODING,
    COMPRESSED_ENCODING,
    COMPRESSED_SCHEMA,
    FRAME_ENCODINGS,
    JSON_ENCODING,
    KEYPOINTS_CDR_ENCODING,
    KEYPOINTS_ENCODING,
    RAW_ENCODING,
    RAW_SCHEMA,
    REPLY_PARAMETER,
    ROS_COMPRESSED_ENCODING,
    ROS_RAW_ENCODING,
    WireAttachment,
    decode_keypoints,
    encode_keypoints,
)

__all__ = [
    "ANNOTATIONS_ENCODING",
    "COMPRESSED_ENCODING",
    "COMPRESSED_SCHEMA",
    "DEFAULT_MAX_PIXELS",
    "FRAME_ENCODINGS",
    "JSON_ENCODING",
    "KEYPOINTS_CDR_ENCODING",
    "KEYPOINTS_ENCODING",
    "RAW_ENCODING",
    "RAW_ENCODINGS",
    "RAW_SCHEMA",
    "REPLY_PARAMETER",
    "ROS_COMPRESSED_ENCODING",
    "ROS_RAW_ENCODING",
    "TIMING_FIELDS",
    "CodecError",
    "ErrorCode",
    "Frame",
    "ImageDecodeError",
    "KeypointsMessage",
    "WireAttachment",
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
    "encode_frame",
    "encode_keypoints",
    "encode_raw_frame",
    "keypoints_message",
]
