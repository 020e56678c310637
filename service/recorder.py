"""Write detections (and optionally frames) to an MCAP file: a ROS 2 bag or a Foxglove file.

Per frame of an image topic ``<topic>``, in one of two profiles (the message definitions
are committed in :mod:`spherefast_service.msgs`; fields in docs/wire-format.md):

* ``<topic>/keypoints``: ``spherefast_msgs/msg/Keypoints`` (ROS 2) or
  ``spherefast.v1.Keypoints`` (protobuf);
* ``<topic>/annotations``: ``foxglove_msgs/msg/ImageAnnotations`` or
  ``foxglove.ImageAnnotations``, one ``POINTS`` annotation at the corners;
* ``<topic>`` itself (``record_frames=True``): the frame, as ``sensor_msgs/msg/Image`` /
  ``CompressedImage`` or ``foxglove.RawImage`` / ``CompressedImage``.

The annotations carry the image's timestamp, which is how Foxglove's Image panel pairs them
with images. A frame is recorded as it arrived: its Foxglove message byte for byte in the
protobuf profile, the same pixels or compressed bytes in a ``sensor_msgs`` message in the
ROS 2 one (a ``RawImage`` made from the pixels when it came without a message).

A ROS 2 bag follows the MCAP registry's ``ros2`` profile (header profile ``ros2``, every
channel ``cdr`` with an ``offered_qos_profiles`` metadata entry, ``ros2msg`` schemas) and
what rosbag2's MCAP storage plugin reads back (the channel metadata ``topic_type_hash``,
topic names with a leading ``/``), so rosbag2 and rosbags open it; copied input channels
that are not CDR are left out of it (rosbag2 refuses a bag whose topics differ in
serialisation format) and counted in :attr:`KeypointRecorder.skipped_copies`.

Durability: the writer is flushed (chunk closed, indexes written, file flushed) whenever
a chunk fills (1 MiB) and at least every ``flush_interval_s`` seconds (default 1 s)
while messages arrive, so a process killed outright loses at most about a second; the
non-seeking reader recovers such a file. :meth:`KeypointRecorder.close` finalises the
file (summary, footer); it runs on ``with`` exit, on an exception, and at interpreter
exit if the owner forgot.

References:
    MCAP format registry, profile ``ros2`` and schema encodings ``ros2msg`` / ``protobuf``
    (mcap.dev/spec/registry); rosbag2_storage_mcap (``offered_qos_profiles`` and
    ``topic_type_hash`` channel metadata).
"""

from __future__ import annotations

import json
import os
import threading
import time
import weakref
from collections import Counter
from typing import IO, Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.records import Channel, Message, Schema
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

from .codec import COMPRESSED_SCHEMA, RAW_SCHEMA, KeypointsMessage
from .codec.messages import (
    ANNOTATION_COLOR,
    FOXGLOVE_PIXEL_OFFSET,
    RosCompressedImage,
    RosImage,
    annotations_proto,
    decode_keypoints_proto,
    encode_annotations_cdr,
    encode_compressed_image_cdr,
    encode_image_cdr,
    encode_keypoints_cdr,
    encode_keypoints_proto,
)
from .msgs import (
    ANNOTATIONS_TYPE,
    COMPRESSED_IMAGE_TYPE,
    IMAGE_TYPE,
    KEYPOINTS_TYPE,
    ros2msg_schema,
    type_hash,
)
from .msgs.keypoints_pb2 import Keypoints as KeypointsProto

__all__ = [
    "FOXGLOVE_PIXEL_OFFSET",
    "PROFILES",
    "ROS2_QOS_PROFILES",
    "KeypointRecorder",
    "RecorderError",
    "annotations_message",
    "frame_message",
    "keypoints_value",
    "raw_image_message",
]

#: The two kinds of file the recorder writes (see the module docstring).
PROFILE_ROS2, PROFILE_FOXGLOVE = "ros2", "foxglove"
PROFILES = (PROFILE_FOXGLOVE, PROFILE_ROS2)
#: ``offered_qos_profiles`` of the channels the recorder makes in a ROS 2 bag: one
#: profile, reliable (1), volatile (2), keep last (1) 10, durations unset (0 = the
#: default), liveliness automatic (1); integer enums, as rosbag2 writes metadata before
#: version 9 and reads every version.
ROS2_QOS_PROFILES = """\
- history: 1
  depth: 10
  reliability: 1
  durability: 2
  deadline:
    sec: 0
    nsec: 0
  lifespan:
    sec: 0
    nsec: 0
  liveliness: 1
  liveliness_lease_duration:
    sec: 0
    nsec: 0
  avoid_ros_namespace_conventions: false"""
_ROS2_IMAGE_TYPES = {RAW_SCHEMA: IMAGE_TYPE, COMPRESSED_SCHEMA: COMPRESSED_IMAGE_TYPE}


class RecorderError(Exception):
    """The recorder was used after close, or its file could not be written."""


def _finish(writer: Writer, fh: IO[bytes]) -> None:
    try:
        writer.finish()
    finally:
        fh.close()


class _StickyErrors:
    """A file whose first write error sticks (a full disk): every later write or flush
    raises it again at once, so nothing lands after the torn record; :attr:`error`."""

    def __init__(self, fh: IO[bytes]) -> None:
        self._fh = fh
        self.error: OSError | None = None

    def write(self, data: bytes) -> int:
        return self._guard(self._fh.write, data)

    def flush(self) -> None:
        self._guard(self._fh.flush)

    def _guard(self, fn: Any, *args: Any) -> Any:
        if self.error is not None:
            raise self.error
        try:
            return fn(*args)
        except OSError as exc:
            self.error = exc
            raise

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fh, name)


def _salvage(path: str, offset: int, profile: str) -> None:
    """End ``path`` after its last complete record and add a footer (no summary): a valid
    MCAP that every reader reads to the end. The scan starts at ``offset`` (the end of the
    last successful flush, a record boundary), so it reads at most a flush interval's
    worth. Cutting frees the torn bytes, so the footer fits on a full disk."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import DataEnd, Footer, Header
    from mcap.stream_reader import StreamReader

    magic = b"\x89MCAP0\r\n"
    with open(path, "r+b") as fh:
        size = os.fstat(fh.fileno()).st_size
        fh.seek(offset)
        end = offset
        try:
            records = StreamReader(
                fh, skip_magic=offset > 0, emit_chunks=True, record_size_limit=max(1, size)
            ).records
            for rec in records:
                if isinstance(rec, (DataEnd, Footer)):
                    break
                end = fh.tell()
        except Exception:  # the torn record: everything before it is kept
            pass
        b = RecordBuilder()
        if end == 0:  # not even the header reached the disk: an empty recording
            Header(profile=profile, library="spherefast").write(b)
        DataEnd(data_section_crc=0).write(b)
        Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
        fh.truncate(end)
        fh.seek(end)
        fh.write((magic if end == 0 else b"") + b.end() + magic)


def annotations_message(
    kps: Any, stamp_ns: int, *, color: tuple[float, float, float, float] = ANNOTATION_COLOR
) -> ImageAnnotations:
    """A ``foxglove.ImageAnnotations`` with one ``POINTS`` annotation at the keypoints.

    Args:
        kps: detector keypoints (``.xy`` ``[N, 2]`` pixels, x = column, y = row).
        stamp_ns: the image's timestamp, nanoseconds.
        color: RGBA in 0..1.
    """
    return annotations_proto(kps.xy, stamp_ns, color=color)


def raw_image_message(image: np.ndarray, stamp_ns: int, frame_id: str) -> RawImage:
    """A ``foxglove.RawImage`` (``mono8`` or ``bgr8``) holding ``image``."""
    img = np.ascontiguousarray(image)
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    msg = RawImage(
        frame_id=frame_id,
        width=img.shape[1],
        height=img.shape[0],
        encoding="mono8" if img.ndim == 2 else "bgr8",
        step=img.strides[0],
        data=img.tobytes(),
    )
    msg.timestamp.seconds, msg.timestamp.nanos = sec, nsec
    return msg


def frame_message(frame: Any) -> tuple[str, bytes]:
    """``(Foxglove schema name, protobuf bytes)`` of a frame as it arrived (the recorder's
    and the live view's image message)."""
    schema = getattr(frame, "schema", RAW_SCHEMA)
    message = getattr(frame, "message", b"")
    if message and schema in (RAW_SCHEMA, COMPRESSED_SCHEMA):
        return schema, bytes(message)
    raw = raw_image_message(frame.image, int(frame.stamp_ns), frame.frame_id)
    return RAW_SCHEMA, raw.SerializeToString()


def _ros2_frame(schema: str, message: bytes) -> bytes:
    """The Foxglove image message as the ``sensor_msgs`` CDR message of the same image."""
    if schema == COMPRESSED_SCHEMA:
        c = CompressedImage.FromString(message)
        return encode_compressed_image_cdr(
            RosCompressedImage(c.timestamp.ToNanoseconds(), c.frame_id, c.format, c.data)
        )
    r = RawImage.FromString(message)
    return encode_image_cdr(
        RosImage(
            r.timestamp.ToNanoseconds(),
            r.frame_id,
            r.height,
            r.width,
            r.encoding,
            False,
            r.step,
            r.data,
        )
    )


def keypoints_value(keypoints: KeypointsMessage | bytes) -> KeypointsMessage:
    """A :meth:`KeypointRecorder.write` ``keypoints`` argument as a message (protobuf
    bytes decoded). Shared with :mod:`~spherefast_service.live_view`, fed alike."""
    if isinstance(keypoints, KeypointsMessage):
        return keypoints
    return decode_keypoints_proto(bytes(keypoints))


class KeypointRecorder:
    """Record keypoints and annotations (optionally frames and input messages) to MCAP.

    Args:
        path: the output file.
        record_frames: also write each frame on ``<topic>`` (see the module docstring).
        atomic: write to ``<path>.partial`` and rename it to ``path`` when closed, so
            ``path`` never holds a half-written file (used by ``process``).
        flush_interval_s: longest time between flushes while messages arrive.
        profile: ``"foxglove"`` (protobuf channels) or ``"ros2"`` (a ROS 2 bag: CDR).

    Thread-safe: the service's workers may write from several threads.

    Raises:
        RecorderError: the file cannot be created.
        ValueError: an unknown profile.

    Example:
        >>> with KeypointRecorder(tmp / "out.mcap", profile="ros2") as rec:  # doctest: +SKIP
        ...     rec.write("cam0", frame, keypoints_message(kps, ...), kps, frame.stamp_ns)
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        record_frames: bool = False,
        atomic: bool = False,
        flush_interval_s: float = 1.0,
        profile: str = PROFILE_FOXGLOVE,
    ) -> None:
        if profile not in PROFILES:
            raise ValueError(f"profile is {profile!r}, expected one of {', '.join(PROFILES)}")
        self.path = os.fspath(path)
        self.record_frames = record_frames
        self.profile = profile
        self._ros2 = profile == PROFILE_ROS2
        self._target = self.path + ".partial" if atomic else self.path
        self._atomic = atomic
        self.flush_interval_s = float(flush_interval_s)
        try:
            self._fh: IO[bytes] = _StickyErrors(open(self._target, "wb"))  # type: ignore[assignment]
        except OSError as exc:
            raise RecorderError(f"cannot create {self._target}: {exc.strerror}") from exc
        self._good_offset = 0  # where the file ended after its last successful flush
        self._writer = Writer(self._fh)
        self._writer.start(profile="ros2" if self._ros2 else "", library="spherefast")
        self._lock = threading.Lock()
        self._closed = False
        self._last_flush = time.monotonic()
        self._finalizer = weakref.finalize(self, _finish, self._writer, self._fh)
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._copied_schemas: dict[int, int] = {}
        self._copied_channels: dict[int, int | None] = {}
        self.frames_written = 0
        #: Input messages :meth:`copy` left out of a ROS 2 bag (not CDR), by topic.
        self.skipped_copies: Counter[str] = Counter()

    # Context manager ------------------------------------------------------------------

    def __enter__(self) -> KeypointRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # Writing --------------------------------------------------------------------------

    def _schema(self, name: str) -> int:
        """The id of schema ``name`` (a ROS 2 type or a Foxglove schema name), registered once."""
        if name not in self._schemas:
            if self._ros2:
                self._schemas[name] = self._writer.register_schema(
                    name, "ros2msg", ros2msg_schema(name).encode()
                )
            else:
                cls = {
                    KEYPOINTS_TYPE: KeypointsProto,
                    ANNOTATIONS_TYPE: ImageAnnotations,
                    COMPRESSED_SCHEMA: CompressedImage,
                }.get(name, RawImage)
                self._schemas[name] = register_schema(self._writer, cls)
        return self._schemas[name]

    def _channel(self, topic: str, kind: str) -> int:
        """The channel of ``kind`` (``"keypoints"``, ``"annotations"`` or a frame's
        Foxglove schema name) for image topic ``topic``."""
        key = (topic, kind)
        if key not in self._channels:
            name = {"keypoints": f"{topic}/keypoints", "annotations": f"{topic}/annotations"}
            channel_topic = name.get(kind, topic)
            if self._ros2:
                ros_type = {"keypoints": KEYPOINTS_TYPE, "annotations": ANNOTATIONS_TYPE}.get(
                    kind
                ) or _ROS2_IMAGE_TYPES[kind]
                self._channels[key] = self._writer.register_channel(
                    "/" + channel_topic.lstrip("/"),
                    "cdr",
                    self._schema(ros_type),
                    {
                        "offered_qos_profiles": ROS2_QOS_PROFILES,
                        "topic_type_hash": type_hash(ros_type),
                    },
                )
            else:
                schema = {"keypoints": KEYPOINTS_TYPE, "annotations": ANNOTATIONS_TYPE}.get(
                    kind, kind
                )
                self._channels[key] = self._writer.register_channel(
                    channel_topic, "protobuf", self._schema(schema)
                )
        return self._channels[key]

    def write(
        self,
        topic: str,
        frame: Any,
        keypoints: KeypointsMessage | bytes,
        kps: Any,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Record one frame's detections.

        Args:
            topic: the image topic (or camera name); outputs go to ``<topic>/keypoints``
                and ``<topic>/annotations``.
            frame: a :class:`spherefast_service.codec.Frame` (``image``, ``frame_id``,
                ``sequence``, ``stamp_ns``).
            keypoints: the frame's :class:`~spherefast_service.codec.KeypointsMessage`
                (:func:`spherefast_service.codec.messages.keypoints_message`), or its
                bytes: a serialised ``spherefast.v1.Keypoints``.
            kps: the :class:`spherefast_warp.Keypoints` for the annotation points (None:
                the keypoints' own positions).
            log_time_ns: MCAP log time of the messages (the input frame's, offline).
            publish_time_ns: MCAP publish time (default: ``log_time_ns``); offline, the
                input message's.
            sequence: MCAP sequence (default: the frame's); offline, the input message's.

        Raises:
            RecorderError: after :meth:`close`.
            CodecError: ``keypoints`` bytes that do not decode.
        """
        msg = keypoints_value(keypoints)
        stamp = int(frame.stamp_ns)
        xy = msg.xy if kps is None else kps.xy
        if self._ros2:
            kp_data, ann = encode_keypoints_cdr(msg), encode_annotations_cdr(xy, stamp)
        else:
            kp_data = encode_keypoints_proto(msg)
            ann = annotations_proto(xy, stamp).SerializeToString()
        img, img_schema = None, RAW_SCHEMA
        if self.record_frames:
            img_schema, img = frame_message(frame)
            if self._ros2:
                img = _ros2_frame(img_schema, img)
        seq = int(frame.sequence if sequence is None else sequence) & 0xFFFFFFFF
        pub = log_time_ns if publish_time_ns is None else publish_time_ns
        with self._lock:
            self._check_open()
            if img is not None:
                self._writer.add_message(
                    self._channel(topic, img_schema), log_time_ns, img, pub, seq
                )
            self._writer.add_message(
                self._channel(topic, "keypoints"), log_time_ns, kp_data, pub, seq
            )
            self._writer.add_message(
                self._channel(topic, "annotations"), log_time_ns, ann, pub, seq
            )
            self.frames_written += 1
            self._maybe_flush()

    def copy(self, schema: Schema | None, channel: Channel, record: Message) -> bool:
        """Copy an input message unchanged (same topic, schema, encoding and times).

        In a ROS 2 bag only CDR channels with ROS 2 schemas are copied (given an
        ``offered_qos_profiles`` entry if they had none); the rest are counted in
        :attr:`skipped_copies`.

        Returns:
            True if the message was written.

        Raises:
            RecorderError: after :meth:`close`.
        """
        with self._lock:
            self._check_open()
            if channel.id not in self._copied_channels:
                self._copied_channels[channel.id] = self._copy_channel(schema, channel)
            cid = self._copied_channels[channel.id]
            if cid is None:
                self.skipped_copies[channel.topic] += 1
                return False
            self._writer.add_message(
                cid, record.log_time, record.data, record.publish_time, record.sequence
            )
            self._maybe_flush()
            return True

    def _copy_channel(self, schema: Schema | None, channel: Channel) -> int | None:
        metadata = dict(channel.metadata)
        if self._ros2:
            ros = schema is not None and schema.encoding in ("ros2msg", "ros2idl")
            if channel.message_encoding != "cdr" or not ros:
                return None
            metadata.setdefault("offered_qos_profiles", ROS2_QOS_PROFILES)
        sid = 0
        if schema is not None:
            sid = self._copied_schemas.get(schema.id, 0)
            if not sid:
                sid = self._writer.register_schema(schema.name, schema.encoding, schema.data)
                self._copied_schemas[schema.id] = sid
        return self._writer.register_channel(channel.topic, channel.message_encoding, sid, metadata)

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """Add an MCAP metadata record; non-string values are stored as JSON.

        Raises:
            RecorderError: after :meth:`close`.
        """
        text = {
            str(k): v if isinstance(v, str) else json.dumps(v, default=float)
            for k, v in data.items()
        }
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, text)

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval_s:
            self._writer.flush()
            self._last_flush = now
            self._good_offset = self._fh.tell()

    def _check_open(self) -> None:
        if self._closed:
            raise RecorderError(f"recorder for {self.path} is closed")

    # Finalising -----------------------------------------------------------------------

    def close(self) -> None:
        """Finalise the file (summary, footer) and, if atomic, rename it into place.

        Idempotent; safe to call from a signal-driven shutdown path.

        Raises:
            RecorderError: the file could not be written (a full disk): it has been cut
                back to its last successful flush and ended with a footer there, so it
                holds every frame up to that flush and every reader reads it.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._finalizer()
            except OSError as exc:
                try:
                    _salvage(self._target, self._good_offset, "ros2" if self._ros2 else "")
                    done = "it ends after its last complete record, finalised there"
                except OSError as again:  # still no room: readable front to back as it is
                    done = f"it could not be finalised ({again.strerror})"
                raise RecorderError(
                    f"writing {self._target} failed: {exc.strerror or exc}; {done}"
                ) from exc
            if self._atomic:
                os.replace(self._target, self.path)

    def discard(self) -> None:
        """Close and delete the output (used when nothing worth keeping was written)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                try:
                    self._finalizer()
                except OSError:  # a full disk: the file goes anyway
                    pass
            if os.path.exists(self._target):
                os.remove(self._target)
