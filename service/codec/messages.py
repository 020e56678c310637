"""The published messages as bytes: keypoints, the overlay and ROS 2 images.

Pure ``bytes <-> values`` functions for the definitions committed in
:mod:`spherefast_service.msgs` (field reference: docs/wire-format.md):

* keypoints: ``spherefast_msgs/msg/Keypoints`` in CDR (:func:`encode_keypoints_cdr`,
  :func:`decode_keypoints_cdr`) and ``spherefast.v1.Keypoints`` in protobuf
  (:func:`encode_keypoints_proto`, :func:`decode_keypoints_proto`); both decode to one
  value, :class:`KeypointsMessage` (made from detector output by :func:`keypoints_message`);
* the overlay: ``foxglove_msgs/msg/ImageAnnotations`` in CDR and ``foxglove.ImageAnnotations``
  in protobuf, one ``POINTS`` annotation at the corners, shifted by +0.5 px because Foxglove
  counts from the corner of the top-left pixel;
* ``sensor_msgs/msg/Image`` and ``CompressedImage`` in CDR, as ROS 2 drivers publish them.

Arrays go through NumPy, never a Python loop per element. Decoders raise
:class:`~spherefast_service.codec.CodecError` (``bad_keypoints`` or ``bad_frame``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from google.protobuf.message import DecodeError

from ..msgs.keypoints_pb2 import Keypoints as KeypointsProto
from .cdr import CdrError, CdrReader, CdrWriter
from .errors import CodecError, ErrorCode

#: The service-side durations every keypoints message carries, seconds.
TIMING_FIELDS = ("queue_s", "decode_s", "detect_s", "total_s")

#: Foxglove's image annotations count from the top-left corner of the top-left pixel;
#: spherefast's pixel centres are integers, so points are shifted by half a pixel.
FOXGLOVE_PIXEL_OFFSET = 0.5
#: Default look of the keypoints overlay: RGBA in 0..1 and the point size in pixels.
ANNOTATION_COLOR = (0.1, 1.0, 0.2, 1.0)
ANNOTATION_THICKNESS = 4.0
_POINTS = 1  # PointsAnnotation.POINTS in both schemas

#: One ``foxglove.PointsAnnotation.points`` entry on the protobuf wire (a 20-byte record:
#: field 3, length 18, then x and y as field 1 and 2 doubles).
_POINT_PB = np.dtype(
    [("tag", "u1"), ("size", "u1"), ("x_tag", "u1"), ("x", "<f8"), ("y_tag", "u1"), ("y", "<f8")]
)


@dataclass(frozen=True, eq=False)
class KeypointsMessage:
    """The keypoints of one image: the fields of ``spherefast_msgs/msg/Keypoints`` and
    ``spherefast.v1.Keypoints`` as arrays (those of ``spherefast_warp.Keypoints``, plus the
    image's metadata, the settings and the service's timing).

    Attributes:
        xy: ``[N, 2]`` float32 pixels, x = column, y = row.
        bearings: ``[N, 3]`` float32 unit vectors, OpenCV camera frame.
        scores: ``[N]`` float32 corner scores.
        truncated: True if the detector found more than ``max_keypoints`` corners.
        image_size_hw: (height, width) of the image in pixels.
        frame_id, sequence, stamp_ns: echoed from the image (sequence: the sender's
            frame counter, from the request's attachment).
        settings: the detector settings used for this image.
        timing: service-side durations in seconds, keys :data:`TIMING_FIELDS`.
        scales: ``[N]`` float32 feature scales, or ``[0]`` when not computed.
        angles: ``[N]`` float32 orientations in radians, or ``[0]``.
        descriptors: ``[N, D]`` uint8 descriptors (D = 32 for ORB/BRIEF), or ``[0, 0]``.
        descriptor: the descriptor type's name (``"orb"``, ...); ``""``: none.
    """

    xy: np.ndarray = field(repr=False)
    bearings: np.ndarray = field(repr=False)
    scores: np.ndarray = field(repr=False)
    truncated: bool
    image_size_hw: tuple[int, int]
    frame_id: str
    sequence: int
    stamp_ns: int
    settings: dict[str, Any]
    timing: dict[str, float]
    scales: np.ndarray = field(default_factory=lambda: np.empty(0, np.float32), repr=False)
    angles: np.ndarray = field(default_factory=lambda: np.empty(0, np.float32), repr=False)
    descriptors: np.ndarray = field(default_factory=lambda: np.empty((0, 0), np.uint8), repr=False)
    descriptor: str = ""

    def __len__(self) -> int:
        return int(self.scores.shape[0])


def _features(
    n: int, scales: Any, angles: Any, descriptors: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The optional per-corner arrays, checked: ``[N]`` or empty each; descriptors
    ``[N, D]`` from ``N * D`` bytes (flat or 2-D), or empty.

    Raises:
        CodecError: ``bad_keypoints`` for a length that is neither N nor 0.
    """
    out = []
    for name, values in (("scales", scales), ("angles", angles)):
        arr = np.empty(0, np.float32) if values is None else np.asarray(values, np.float32)
        arr = arr.reshape(-1)
        if arr.size not in (0, n):
            raise CodecError(ErrorCode.BAD_KEYPOINTS, f"{arr.size} {name} for {n} keypoints")
        out.append(arr)
    desc = np.empty(0, np.uint8) if descriptors is None else np.asarray(descriptors, np.uint8)
    if desc.size == 0:
        desc = np.empty((0, 0), np.uint8)
    elif n == 0 or desc.size % n:
        raise CodecError(ErrorCode.BAD_KEYPOINTS, f"{desc.size} descriptor bytes for {n} keypoints")
    else:
        desc = desc.reshape(n, desc.size // n)
    return out[0], out[1], desc


def keypoints_message(
    kps: Any,
    *,
    frame_id: str = "",
    sequence: int = 0,
    stamp_ns: int = 0,
    settings: Mapping[str, Any] | None = None,
    timing: Mapping[str, float] | None = None,
) -> KeypointsMessage:
    """Detector output (``spherefast_warp.Keypoints`` or a look-alike) as a message value.

    Args:
        kps: anything with ``xy [N, 2]``, ``bearings [N, 3]``, ``scores [N]``,
            ``truncated`` and ``image_size_hw``; and, if it has them, ``scales``,
            ``angles``, ``descriptors`` and ``descriptor`` (else they are left empty).
        frame_id, sequence, stamp_ns: echoed from the image.
        settings: JSON-serialisable detector settings (``SphereFast.settings``).
        timing: durations in seconds, keys among ``TIMING_FIELDS`` (missing = 0).

    Raises:
        CodecError: ``bad_keypoints`` for shapes that disagree or unknown timing keys.
    """
    xy = np.asarray(kps.xy, np.float32).reshape(-1, 2)
    bearings = np.asarray(kps.bearings, np.float32).reshape(-1, 3)
    scores = np.asarray(kps.scores, np.float32).reshape(-1)
    if not len(xy) == len(bearings) == len(scores):
        raise CodecError(
            ErrorCode.BAD_KEYPOINTS,
            f"{len(xy)} pixels, {len(bearings)} bearings and {len(scores)} scores differ",
        )
    unknown = set(timing or {}) - set(TIMING_FIELDS)
    if unknown:
        raise CodecError(ErrorCode.BAD_KEYPOINTS, f"unknown timing keys {sorted(unknown)}")
    height, width = (int(v) for v in kps.image_size_hw)
    scales, angles, descriptors = _features(
        len(scores),
        getattr(kps, "scales", None),
        getattr(kps, "angles", None),
        getattr(kps, "descriptors", None),
    )
    return KeypointsMessage(
        xy=xy,
        bearings=bearings,
        scores=scores,
        truncated=bool(kps.truncated),
        image_size_hw=(height, width),
        frame_id=frame_id,
        sequence=int(sequence),
        stamp_ns=int(stamp_ns),
        settings=dict(settings or {}),
        timing={k: float((timing or {}).get(k, 0.0)) for k in TIMING_FIELDS},
        scales=scales,
        angles=angles,
        descriptors=descriptors,
        descriptor=str(getattr(kps, "descriptor", "") or ""),
    )


def _settings_json(settings: Mapping[str, Any]) -> str:
    return json.dumps(dict(settings), sort_keys=True, default=_json_default)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def _message(
    xy: np.ndarray,
    bearings: np.ndarray,
    scores: np.ndarray,
    truncated: bool,
    hw: tuple[int, int],
    frame_id: str,
    sequence: int,
    stamp_ns: int,
    settings: str,
    timing: list[float],
    features: tuple[Any, Any, Any, str],
) -> KeypointsMessage:
    n = len(scores)
    if xy.size != 2 * n or bearings.size != 3 * n:
        raise CodecError(
            ErrorCode.BAD_KEYPOINTS,
            f"{xy.size} position values and {bearings.size} bearing values for {n} scores",
        )
    try:
        parsed = json.loads(settings) if settings else {}
    except ValueError as exc:
        raise CodecError(ErrorCode.BAD_KEYPOINTS, f"settings are not JSON: {exc}") from exc
    return KeypointsMessage(
        xy=xy.reshape(n, 2),
        bearings=bearings.reshape(n, 3),
        scores=scores,
        truncated=truncated,
        image_size_hw=hw,
        frame_id=frame_id,
        sequence=sequence,
        stamp_ns=stamp_ns,
        settings=parsed if isinstance(parsed, dict) else {},
        timing=dict(zip(TIMING_FIELDS, timing, strict=True)),
        **dict(zip(("scales", "angles", "descriptors"), _features(n, *features[:3]))),
        descriptor=features[3],
    )


# spherefast_msgs/msg/Keypoints (CDR) -------------------------------------------------


def encode_keypoints_cdr(msg: KeypointsMessage) -> bytes:
    """``msg`` as a ``spherefast_msgs/msg/Keypoints`` CDR payload (encapsulation included).

    Example:
        >>> from types import SimpleNamespace as NS
        >>> kps = NS(xy=np.ones((1, 2)), bearings=np.zeros((1, 3)), scores=np.ones(1),
        ...          truncated=False, image_size_hw=(4, 5))
        >>> decode_keypoints_cdr(encode_keypoints_cdr(keypoints_message(kps, sequence=3))).sequence
        3
    """
    w = CdrWriter()
    w.header(msg.stamp_ns, msg.frame_id)
    w.uint32(msg.image_size_hw[0])
    w.uint32(msg.image_size_hw[1])
    w.uint64(msg.sequence)
    w.boolean(msg.truncated)
    w.array(msg.xy, "<f4")
    w.array(msg.bearings, "<f4")
    w.array(msg.scores, "<f4")
    w.string(_settings_json(msg.settings))
    for name in TIMING_FIELDS:
        w.float32(msg.timing.get(name, 0.0))
    w.array(msg.scales, "<f4")
    w.array(msg.angles, "<f4")
    w.array(msg.descriptors.reshape(-1), "u1")
    w.string(msg.descriptor)
    return w.getvalue()


def decode_keypoints_cdr(data: bytes | bytearray | memoryview) -> KeypointsMessage:
    """Decode a ``spherefast_msgs/msg/Keypoints`` CDR payload.

    Raises:
        CodecError: ``bad_keypoints`` for bytes that are not such a message.
    """
    try:
        r = CdrReader(data)
        stamp, frame_id = r.header()
        hw = (r.uint32(), r.uint32())
        sequence, truncated = r.uint64(), r.boolean()
        xy, bearings, scores = r.array("<f4"), r.array("<f4"), r.array("<f4")
        settings = r.string()
        timing = [r.float32() for _ in TIMING_FIELDS]
        # Version 1.1 fields; a 1.0 message ends here. Bytes after the last known field
        # (a later minor version's) are ignored.
        features: tuple[Any, Any, Any, str] = (None, None, None, "")
        if r.remaining:
            features = (r.array("<f4"), r.array("<f4"), r.array("u1"), r.string())
    except CdrError as exc:
        raise CodecError(ErrorCode.BAD_KEYPOINTS, f"spherefast_msgs/msg/Keypoints: {exc}") from exc
    return _message(
        xy, bearings, scores, truncated, hw, frame_id, sequence, stamp, settings, timing, features
    )


# spherefast.v1.Keypoints (protobuf) --------------------------------------------------

_ARRAY_FIELDS = ("positions", "bearings", "scores", "scales", "angles")
_FIELD_NUMBERS = {f.name: f.number for f in KeypointsProto.DESCRIPTOR.fields}


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _packed_floats(name: str, values: np.ndarray) -> bytes:
    """A packed ``repeated float`` field on the protobuf wire: tag, length, float32 LE."""
    data = np.ascontiguousarray(values, "<f4").tobytes()
    if not data:
        return b""
    return _varint(_FIELD_NUMBERS[name] << 3 | 2) + _varint(len(data)) + data


def encode_keypoints_proto(msg: KeypointsMessage) -> bytes:
    """``msg`` as a serialised ``spherefast.v1.Keypoints``.

    The scalar fields go through the generated class; the float arrays are written
    as packed fields straight from NumPy (a message is the concatenation of its fields,
    so the bytes parse as one message).

    Example:
        >>> from types import SimpleNamespace as NS
        >>> kps = NS(xy=np.ones((1, 2)), bearings=np.zeros((1, 3)), scores=np.ones(1),
        ...          truncated=False, image_size_hw=(4, 5))
        >>> decode_keypoints_proto(encode_keypoints_proto(keypoints_message(kps))).xy
        array([[1., 1.]], dtype=float32)
    """
    pb = KeypointsProto(
        frame_id=msg.frame_id,
        height=msg.image_size_hw[0],
        width=msg.image_size_hw[1],
        sequence=msg.sequence,
        truncated=msg.truncated,
        settings=_settings_json(msg.settings),
        descriptors=msg.descriptors.tobytes(),
        descriptor=msg.descriptor,
    )
    pb.timestamp.FromNanoseconds(msg.stamp_ns)
    for name in TIMING_FIELDS:
        setattr(pb, name, msg.timing.get(name, 0.0))
    arrays = (msg.xy, msg.bearings, msg.scores, msg.scales, msg.angles)
    return pb.SerializeToString() + b"".join(map(_packed_floats, _ARRAY_FIELDS, arrays))


def decode_keypoints_proto(data: bytes | bytearray | memoryview) -> KeypointsMessage:
    """Decode a serialised ``spherefast.v1.Keypoints``.

    Raises:
        CodecError: ``bad_keypoints`` for bytes that are not such a message.
    """
    try:
        pb = KeypointsProto.FromString(bytes(data))
    except DecodeError as exc:
        raise CodecError(ErrorCode.BAD_KEYPOINTS, f"spherefast.v1.Keypoints: {exc}") from exc
    xy, bearings, scores, scales, angles = (
        np.array(getattr(pb, k), np.float32) for k in _ARRAY_FIELDS
    )
    descriptors = np.frombuffer(pb.descriptors, np.uint8)
    return _message(
        xy,
        bearings,
        scores,
        pb.truncated,
        (pb.height, pb.width),
        pb.frame_id,
        pb.sequence,
        pb.timestamp.ToNanoseconds(),
        pb.settings,
        [getattr(pb, k) for k in TIMING_FIELDS],
        (scales, angles, descriptors, pb.descriptor),
    )


# The overlay -----------------------------------------------------------------------------


def annotations_proto(
    xy: Any,
    stamp_ns: int,
    *,
    color: tuple[float, float, float, float] = ANNOTATION_COLOR,
    thickness: float = ANNOTATION_THICKNESS,
) -> ImageAnnotations:
    """A ``foxglove.ImageAnnotations`` with one ``POINTS`` annotation at ``xy`` (+0.5 px).

    Args:
        xy: ``[N, 2]`` pixels, x = column, y = row, pixel centres at integers.
        stamp_ns: the image's timestamp (how Foxglove pairs annotations with images).
        color: RGBA in 0..1.
        thickness: point size in pixels.
    """
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    msg = ImageAnnotations()
    pts = msg.points.add()
    pts.timestamp.seconds, pts.timestamp.nanos = sec, nsec
    pts.type = PointsAnnotation.POINTS
    pts.thickness = thickness
    pts.outline_color.CopyFrom(Color(r=color[0], g=color[1], b=color[2], a=color[3]))
    shifted = np.asarray(xy, np.float64).reshape(-1, 2) + FOXGLOVE_PIXEL_OFFSET
    # Thousands of Point2 objects cost ~5 ms a frame in Python; their wire bytes are one
    # NumPy write.
    wire = np.empty(len(shifted), _POINT_PB)
    wire["tag"], wire["size"], wire["x_tag"], wire["y_tag"] = 0x1A, 18, 0x09, 0x11
    wire["x"], wire["y"] = shifted[:, 0], shifted[:, 1]
    pts.MergeFromString(wire.tobytes())
    return msg


def encode_annotations_cdr(
    xy: Any,
    stamp_ns: int,
    *,
    color: tuple[float, float, float, float] = ANNOTATION_COLOR,
    thickness: float = ANNOTATION_THICKNESS,
) -> bytes:
    """A ``foxglove_msgs/msg/ImageAnnotations`` CDR payload: one ``POINTS`` annotation.

    Same arguments as :func:`annotations_proto`.

    Example:
        >>> len(encode_annotations_cdr(np.zeros((2, 2)), 5))
        144
    """
    w = CdrWriter()
    w.uint32(0)  # circles
    w.uint32(1)  # points: one PointsAnnotation
    w.time(stamp_ns)
    w.uint8(_POINTS)
    shifted = np.asarray(xy, "<f8").reshape(-1, 2) + FOXGLOVE_PIXEL_OFFSET
    w.uint32(len(shifted))
    w.raw(shifted.tobytes(), 8)  # Point2 = float64 x, y: 16 bytes, 8-aligned
    w.array(np.asarray(color, "<f8"), "<f8", sequence=False)  # outline_color
    w.uint32(0)  # outline_colors
    w.array(np.zeros(4), "<f8", sequence=False)  # fill_color: transparent
    w.float64(thickness)
    w.uint32(0)  # texts
    return w.getvalue()


# sensor_msgs/msg/Image and CompressedImage (CDR) ------------------------------------------


@dataclass(frozen=True, eq=False)
class RosImage:
    """The fields of a ``sensor_msgs/msg/Image`` (``data`` may be a view of the payload)."""

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    encoding: str
    is_bigendian: bool
    step: int
    data: bytes | memoryview = field(repr=False)


@dataclass(frozen=True, eq=False)
class RosCompressedImage:
    """The fields of a ``sensor_msgs/msg/CompressedImage``."""

    stamp_ns: int
    frame_id: str
    format: str
    data: bytes | memoryview = field(repr=False)


def encode_image_cdr(img: RosImage) -> bytes:
    """A ``sensor_msgs/msg/Image`` CDR payload.

    Example:
        >>> msg = RosImage(7, "cam", 1, 2, "mono8", False, 2, b"ab")
        >>> decode_image_cdr(encode_image_cdr(msg)).encoding
        'mono8'
    """
    w = CdrWriter()
    w.header(img.stamp_ns, img.frame_id)
    w.uint32(img.height)
    w.uint32(img.width)
    w.string(img.encoding)
    w.uint8(1 if img.is_bigendian else 0)
    w.uint32(img.step)
    w.array(np.frombuffer(img.data, np.uint8), "u1")
    return w.getvalue()


def decode_image_cdr(data: bytes | bytearray | memoryview) -> RosImage:
    """Decode a ``sensor_msgs/msg/Image`` CDR payload (pixels are not copied).

    Raises:
        CodecError: ``bad_frame`` for bytes that are not such a message.
    """
    try:
        r = CdrReader(data)
        stamp, frame_id = r.header()
        height, width, encoding = r.uint32(), r.uint32(), r.string()
        is_bigendian, step = r.uint8() != 0, r.uint32()
        pixels = r.bytes_view()
    except CdrError as exc:
        raise CodecError(ErrorCode.BAD_FRAME, f"sensor_msgs/msg/Image: {exc}") from exc
    return RosImage(stamp, frame_id, height, width, encoding, is_bigendian, step, pixels)


def encode_compressed_image_cdr(img: RosCompressedImage) -> bytes:
    """A ``sensor_msgs/msg/CompressedImage`` CDR payload."""
    w = CdrWriter()
    w.header(img.stamp_ns, img.frame_id)
    w.string(img.format)
    w.array(np.frombuffer(img.data, np.uint8), "u1")
    return w.getvalue()


def decode_compressed_image_cdr(data: bytes | bytearray | memoryview) -> RosCompressedImage:
    """Decode a ``sensor_msgs/msg/CompressedImage`` CDR payload (bytes are not copied).

    Raises:
        CodecError: ``bad_frame`` for bytes that are not such a message.
    """
    try:
        r = CdrReader(data)
        stamp, frame_id = r.header()
        fmt = r.string()
        payload = r.bytes_view()
    except CdrError as exc:
        raise CodecError(ErrorCode.BAD_FRAME, f"sensor_msgs/msg/CompressedImage: {exc}") from exc
    return RosCompressedImage(stamp, frame_id, fmt, payload)
