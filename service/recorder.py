"""Write detections (and optionally frames) to an MCAP file that Foxglove can show.

Per frame of an image topic ``<topic>``:

* ``<topic>/keypoints``: the compact binary keypoints payload of :mod:`spherefast_service.codec`
  (the same bytes the service publishes), on a channel with a registered schema
  (name ``spherefast.Keypoints``, encoding ``spherefast-sfkp``; the schema data is the
  layout as text);
* ``<topic>/annotations``: ``foxglove.ImageAnnotations`` (protobuf) with one
  ``POINTS`` annotation; its timestamp is the image's, which is how Foxglove's Image panel
  pairs annotations with images;
* ``<topic>`` itself (``record_frames=True``): the frame, byte for byte the Foxglove
  ``RawImage``/``CompressedImage`` message it arrived as (``Frame.message``), or a
  ``foxglove.RawImage`` made from its pixels when it has none.

Durability: the writer is flushed (chunk closed, indexes written, file flushed) whenever
a chunk fills (1 MiB) and at least every ``flush_interval_s`` seconds (default 1 s)
while messages arrive, so a process killed outright loses at most about a second; the
non-seeking reader recovers such a file. :meth:`KeypointRecorder.close` finalises the
file (summary, footer); it runs on ``with`` exit, on an exception, and at interpreter
exit if the owner forgot.
"""

from __future__ import annotations

import json
import os
import threading
import time
import weakref
from typing import IO, Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.records import Channel, Message, Schema
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

from .codec import COMPRESSED_SCHEMA, KEYPOINT_FIELDS, RAW_SCHEMA
from .codec.keypoints import KEYPOINTS_VERSION

#: Name and encodings of the keypoints channel's schema.
KEYPOINTS_SCHEMA_NAME = "spherefast.Keypoints"
KEYPOINTS_ENCODING = "spherefast-sfkp"
_KEYPOINTS_SCHEMA_TEXT = (
    "spherefast keypoints: the binary payload of spherefast_service.codec.encode_keypoints "
    f"(magic 'SFKP', version {KEYPOINTS_VERSION}, little-endian header, frame_id, settings "
    f"JSON, then N x {len(KEYPOINT_FIELDS)} float32 ({', '.join(KEYPOINT_FIELDS)}); "
    "byte layout in docs/wire-format.md#keypoints). Decode with "
    "spherefast_service.codec.decode_keypoints.\n"
)
#: Foxglove's point annotations count from the top-left corner of the top-left pixel;
#: spherefast's pixel centres are integers, so points are shifted by half a pixel.
FOXGLOVE_PIXEL_OFFSET = 0.5


#: One ``PointsAnnotation.points`` entry on the wire (a packed 20-byte record).
_POINT_WIRE = np.dtype([("tag", "u1"), ("size", "u1"), ("x_tag", "u1"), ("x", "<f8"),
                        ("y_tag", "u1"), ("y", "<f8")])  # fmt: skip


class RecorderError(Exception):
    """The recorder was used after close, or its file could not be written."""


def _finish(writer: Writer, fh: IO[bytes]) -> None:
    try:
        writer.finish()
    finally:
        fh.close()


def annotations_message(
    kps: Any, stamp_ns: int, *, color: tuple[float, float, float, float] = (0.1, 1.0, 0.2, 1.0)
) -> ImageAnnotations:
    """A ``foxglove.ImageAnnotations`` with one ``POINTS`` annotation at the keypoints.

    Args:
        kps: detector keypoints (``.xy`` ``[N, 2]`` pixels, x = column, y = row).
        stamp_ns: the image's timestamp, nanoseconds.
        color: RGBA in 0..1.
    """
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    msg = ImageAnnotations()
    pts = msg.points.add()
    pts.timestamp.seconds, pts.timestamp.nanos = sec, nsec
    pts.type = PointsAnnotation.POINTS
    pts.thickness = 4.0
    pts.outline_color.CopyFrom(Color(r=color[0], g=color[1], b=color[2], a=color[3]))
    xy = np.asarray(kps.xy, dtype=np.float64).reshape(-1, 2) + FOXGLOVE_PIXEL_OFFSET
    # Thousands of Point2 objects cost ~5 ms a frame in Python; their protobuf wire bytes
    # (field 3, length 18, then x and y as field 1 and 2 doubles) are one NumPy write.
    wire = np.empty(len(xy), _POINT_WIRE)
    wire["tag"], wire["size"], wire["x_tag"], wire["y_tag"] = 0x1A, 18, 0x09, 0x11
    wire["x"], wire["y"] = xy[:, 0], xy[:, 1]
    pts.MergeFromString(wire.tobytes())
    return msg


def raw_image_message(image: np.ndarray, stamp_ns: int, frame_id: str) -> RawImage:
    """A ``foxglove.RawImage`` (``mono8`` or ``bgr8``) holding ``image``."""
    img = np.ascontiguousarray(image)
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    msg = RawImage(frame_id=frame_id, width=img.shape[1], height=img.shape[0],
                   encoding="mono8" if img.ndim == 2 else "bgr8", step=img.strides[0],
                   data=img.tobytes())  # fmt: skip
    msg.timestamp.seconds, msg.timestamp.nanos = sec, nsec
    return msg


class KeypointRecorder:
    """Record keypoints and annotations (optionally frames and input messages) to MCAP.

    Args:
        path: the output file.
        record_frames: also write each frame on ``<topic>`` (see the module docstring).
        atomic: write to ``<path>.partial`` and rename it to ``path`` when closed, so
            ``path`` never holds a half-written file (used by ``process``).
        flush_interval_s: longest time between flushes while messages arrive.

    Thread-safe: the service's workers may write from several threads.

    Raises:
        RecorderError: the file cannot be created.

    Example:
        >>> with KeypointRecorder(tmp / "out.mcap") as rec:  # doctest: +SKIP
        ...     rec.write("cam0", frame, encode_keypoints(kps, ...), kps, frame.stamp_ns)
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        record_frames: bool = False,
        atomic: bool = False,
        flush_interval_s: float = 1.0,
    ) -> None:
        self.path = os.fspath(path)
        self.record_frames = record_frames
        self._target = self.path + ".partial" if atomic else self.path
        self._atomic = atomic
        self.flush_interval_s = float(flush_interval_s)
        try:
            self._fh: IO[bytes] = open(self._target, "wb")
        except OSError as exc:
            raise RecorderError(f"cannot create {self._target}: {exc.strerror}") from exc
        self._writer = Writer(self._fh)
        self._writer.start(profile="", library="spherefast")
        self._lock = threading.Lock()
        self._closed = False
        self._last_flush = time.monotonic()
        self._finalizer = weakref.finalize(self, _finish, self._writer, self._fh)
        self._kp_schema = self._writer.register_schema(
            KEYPOINTS_SCHEMA_NAME, KEYPOINTS_ENCODING, _KEYPOINTS_SCHEMA_TEXT.encode()
        )
        self._ann_schema = register_schema(self._writer, ImageAnnotations)
        self._img_schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._copied_schemas: dict[int, int] = {}
        self._copied_channels: dict[int, int] = {}
        self.frames_written = 0

    # Context manager ------------------------------------------------------------------

    def __enter__(self) -> KeypointRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # Writing --------------------------------------------------------------------------

    def _channel(self, topic: str, kind: str) -> int:
        key = (topic, kind)
        if key not in self._channels:
            if kind == "keypoints":
                cid = self._writer.register_channel(f"{topic}/keypoints", KEYPOINTS_ENCODING,
                                                    self._kp_schema)  # fmt: skip
            elif kind == "annotations":
                cid = self._writer.register_channel(f"{topic}/annotations", "protobuf",
                                                    self._ann_schema)  # fmt: skip
            else:  # an image schema name: one channel per (topic, schema)
                if kind not in self._img_schemas:
                    cls = CompressedImage if kind == COMPRESSED_SCHEMA else RawImage
                    self._img_schemas[kind] = register_schema(self._writer, cls)
                cid = self._writer.register_channel(topic, "protobuf", self._img_schemas[kind])
            self._channels[key] = cid
        return self._channels[key]

    def write(
        self, topic: str, frame: Any, keypoints_payload: bytes, kps: Any, log_time_ns: int
    ) -> None:
        """Record one frame's detections.

        Args:
            topic: the image topic (or camera name); outputs go to ``<topic>/keypoints``
                and ``<topic>/annotations``.
            frame: a :class:`spherefast_service.codec.Frame` (``image``, ``frame_id``, ``sequence``,
                ``stamp_ns``).
            keypoints_payload: ``spherefast_service.codec.encode_keypoints(...)`` bytes.
            kps: the :class:`spherefast_warp.Keypoints` (for the annotation points).
            log_time_ns: MCAP log time of the messages (the input frame's, offline).

        Raises:
            RecorderError: after :meth:`close`.
        """
        stamp = int(frame.stamp_ns)
        ann = annotations_message(kps, stamp).SerializeToString()
        img, img_schema = None, RAW_SCHEMA
        if self.record_frames:
            img_schema = getattr(frame, "schema", RAW_SCHEMA)
            img = getattr(frame, "message", b"")
            if not img or img_schema not in (RAW_SCHEMA, COMPRESSED_SCHEMA):
                img_schema = RAW_SCHEMA
                img = raw_image_message(frame.image, stamp, frame.frame_id).SerializeToString()
        seq = int(frame.sequence) & 0xFFFFFFFF
        with self._lock:
            self._check_open()
            if img is not None:
                self._writer.add_message(self._channel(topic, img_schema), log_time_ns, img,
                                         log_time_ns, seq)  # fmt: skip
            self._writer.add_message(self._channel(topic, "keypoints"), log_time_ns,
                                     bytes(keypoints_payload), log_time_ns, seq)  # fmt: skip
            self._writer.add_message(self._channel(topic, "annotations"), log_time_ns, ann,
                                     log_time_ns, seq)  # fmt: skip
            self.frames_written += 1
            self._maybe_flush()

    def copy(self, schema: Schema | None, channel: Channel, record: Message) -> None:
        """Copy an input message unchanged (same topic, schema, encoding and times).

        Raises:
            RecorderError: after :meth:`close`.
        """
        with self._lock:
            self._check_open()
            cid = self._copied_channels.get(channel.id)
            if cid is None:
                sid = 0
                if schema is not None:
                    sid = self._copied_schemas.get(schema.id, 0)
                    if not sid:
                        sid = self._writer.register_schema(schema.name, schema.encoding,
                                                           schema.data)  # fmt: skip
                        self._copied_schemas[schema.id] = sid
                cid = self._writer.register_channel(channel.topic, channel.message_encoding,
                                                    sid, dict(channel.metadata))  # fmt: skip
                self._copied_channels[channel.id] = cid
            self._writer.add_message(cid, record.log_time, record.data, record.publish_time,
                                     record.sequence)  # fmt: skip
            self._maybe_flush()

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """Add an MCAP metadata record; non-string values are stored as JSON.

        Raises:
            RecorderError: after :meth:`close`.
        """
        text = {str(k): v if isinstance(v, str) else json.dumps(v, default=float)
                for k, v in data.items()}  # fmt: skip
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, text)

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval_s:
            self._writer.flush()
            self._last_flush = now

    def _check_open(self) -> None:
        if self._closed:
            raise RecorderError(f"recorder for {self.path} is closed")

    # Finalising -----------------------------------------------------------------------

    def close(self) -> None:
        """Finalise the file (summary, footer) and, if atomic, rename it into place.

        Idempotent; safe to call from a signal-driven shutdown path.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._finalizer()
            if self._atomic:
                os.replace(self._target, self.path)

    def discard(self) -> None:
        """Close and delete the output (used when nothing worth keeping was written)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._finalizer()
            if os.path.exists(self._target):
                os.remove(self._target)
