"""The Zenoh side of the detection service: one session, its declarations, its threads.

Key expressions (``<camera>`` is a configured camera id; built by :mod:`spherefast_service.keys`;
payloads, encodings and the attachment: docs/wire-format.md, :mod:`.codec.wire`):

* ``spherefast/v1/<camera>/image``: subscribed; frames to detect on (the stream path):
  Foxglove or ``sensor_msgs`` image messages, their Zenoh encoding set;
* ``spherefast/v1/<camera>/keypoints``: published, one ``spherefast.v1.Keypoints`` per
  processed stream frame (attachment echoed, HLC timestamp); ``.../annotations``: the
  ``foxglove.ImageAnnotations`` overlay of each, while someone subscribes;
* ``spherefast/v1/<camera>/detect``: queryable; payload a frame, reply its keypoints
  (protobuf, or CDR for a CDR frame or ``reply=cdr``); selector parameters override the
  detector's per-frame options for that request (``threshold``, ``n``, ...:
  :data:`spherefast_warp.config.FRAME_KEYS`);
* ``spherefast/v1/<camera>/info``: queryable; JSON with the model, size, settings,
  ``settings_digest``, counters;
* ``spherefast/v1/<camera>/instance/<instance>/detect`` and ``.../info``: the same
  queryables, addressed to this instance only (replica selection);
* ``spherefast/v1/**/detect`` and ``spherefast/v1/**/info``: non-complete catch-alls for
  the queries no camera's queryable takes (Zenoh routes a query to a complete queryable
  when one exists, so instances never answer for each other's cameras). A name that is
  not a camera id (a ``/`` in it, empty) gets ``bad_request``; a camera nobody announces
  gets ``unknown_camera``; a camera (or instance) some instance announced earlier but
  none announces now gets ``shutting_down`` (retry: its instance is stopping or
  restarting);
* liveliness tokens ``spherefast/v1/service/<instance>`` and, per camera,
  ``spherefast/v1/<camera>/service/<instance>``: who serves what.

Every query gets a reply: callbacks never block and never call Zenoh, except that when
the control queue is full a refusal (``busy``) is sent from the callback itself rather
than dropping the query. Frames larger than the camera accepts are refused before their
payload is copied (``too_large``), and Zenoh's link limit
(``transport/link/rx/max_message_size``) is set from the cameras, so no peer can make the
service reassemble a message of more than a few frames' size.

Two instances may serve the same camera id only with identical calibration, mask and
detector settings (replicas: they answer alike; a client sends each query to one of them,
by instance key). An instance that finds the camera already served with other settings
refuses to start (:class:`CameraClashError`). Replicas share a camera's stream: each
processes the frames whose sequence falls to it over the sorted live replicas
(:class:`~spherefast_service.replicas.StreamPartition`; ``stats.stream_other_replica``
counts the others'), so each frame is processed once. A camera's token is declared once
its queryables are, so a replica is announced when it can answer.
"""

from __future__ import annotations

import collections
import hashlib
import itertools
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, cast

import numpy as np
import zenoh

from spherefast_warp import __version__
from spherefast_warp.config import BUILD_KEYS
from spherefast_warp.errors import DeviceError

from .codec import (
    ANNOTATIONS_ENCODING,
    FRAME_ENCODINGS,
    JSON_ENCODING,
    KEYPOINTS_CDR_ENCODING,
    KEYPOINTS_ENCODING,
    REPLY_PARAMETER,
    CodecError,
    ErrorCode,
    KeypointsMessage,
    WireAttachment,
    encode_error,
    encode_keypoints,
)
from .codec.messages import annotations_proto, encode_annotations_cdr, encode_keypoints_cdr
from .codec.wire import ATTACHMENT_SIZE, PROTOBUF, reply_family
from .config import DEFAULT_LISTEN, CameraConfig, ServiceConfig
from .keys import (
    VERSION,
    camera_id_problem,
    camera_liveliness_key,
    instance_key,
    key,
    liveliness_key,
    parse_camera_liveliness,
    parse_key,
)
from .pipeline import CameraPipeline, Job
from .replicas import ReplicaSet, StreamPartition, frame_key
from .ros2_zenoh import Ros2Node, Ros2ZenohError, frame_from_sample
from .zenoh_config import MIN_RX_MESSAGE_BYTES, RX_MESSAGE_KEY

#: Zenoh configuration the service sets unless its configuration says otherwise: HLC
#: timestamps on every sample it publishes (replies get one explicitly).
_TIMESTAMPING_KEY = "timestamping/enabled"

log = logging.getLogger("spherefast.service")

_CONTROL_QUEUE = 1024
#: How long the start waits for other instances' ``info`` replies (the clash check).
_DISCOVERY_S = 2.0
#: Settings that may differ between replicas (where it runs, what it costs).
_REPLICA_FREE_KEYS = frozenset({"device", "lut_bytes_per_pixel"})


class CameraClashError(RuntimeError):
    """Another instance already serves one of this instance's camera ids with other
    settings: this one refuses to start (it would answer differently)."""


def frame_limit(size_hw: tuple[int, int]) -> int:
    """The largest frame payload a camera of ``size_hw`` accepts by default, bytes:
    twice its raw BGR frame (a noisy PNG or JPEG can exceed the raw size) plus 64 KiB of
    envelope (frame id, metadata)."""
    h, w = size_hw
    return 2 * h * w * 3 + 65536


def build_detector(cam: CameraConfig, device: str | None) -> Any:
    """The default detector factory: ``SphereFast`` from the camera's files and options.

    Raises:
        spherefast_warp.SphereFastError: bad calibration, mask, option or device.
    """
    from spherefast_warp import SphereFast
    from spherefast_warp.camera import load
    from spherefast_warp.masks import load_mask

    model = load(cam.calibration)
    mask: Any = None if cam.mask is None else load_mask(cam.mask, model.size_hw)
    if mask is None and cam.auto_mask:
        mask = "auto"  # the valid region, fitted to the camera's frames (a black warm-up
        # frame below adds nothing to its per-pixel maximum)
    det = SphereFast(model, cam.detector, mask=mask, device=device)
    # One detection now, so a device that fails on first use (driver, memory, kernel
    # load) fails the start, where the CPU fallback can still apply, not the first request.
    try:
        det.detect(np.zeros(model.size_hw, np.uint8))
    except RuntimeError as exc:
        raise DeviceError(f"device {det.device} failed its first detection: {exc}") from exc
    return det


class DetectionService:
    """The detection service: detectors, Zenoh declarations and worker threads.

    A context manager; :meth:`close` (also on ``with`` exit) stops taking work, answers
    everything already queued, finalises the recording and closes the session.

    Args:
        config: the validated configuration.
        detector_factory: ``(CameraConfig, device) -> detector``; tests inject fakes.
        recorder: an object with ``write(topic, frame, payload, kps, log_time_ns)`` and
            ``close()`` (a ``KeypointRecorder``); None opens ``config.record`` if set.

    Example:
        >>> with DetectionService(load_config("service.toml")) as svc:  # doctest: +SKIP
        ...     svc.wait()
    """

    def __init__(
        self,
        config: ServiceConfig,
        *,
        detector_factory: Callable[..., Any] | None = None,
        recorder: Any = None,
    ) -> None:
        self.config = config
        self._factory = detector_factory or build_detector
        self._recorder = recorder
        self._live_view: Any = None  # config.foxglove_port: a LiveView, fed like the recorder
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._tokens: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._annotation_publishers: dict[str, zenoh.Publisher] = {}
        self._ros: Ros2Node | None = None
        self._ros_publishers: dict[str, tuple[Any, Any]] = {}
        self.pipelines: dict[str, CameraPipeline] = {}
        self._control: queue.Queue[Any] = queue.Queue(maxsize=_CONTROL_QUEUE)
        self._record_q: queue.Queue[Any] = queue.Queue(maxsize=256)
        self._threads: list[threading.Thread] = []
        self._stopped = threading.Event()
        self._closed = False
        self.instance = config.instance or ""
        self.started_ns = 0
        self.frame_limits: dict[str, int] = {}
        self._mask_digests: dict[str, str | None] = {}
        # Liveliness: camera -> instances announcing it now; cameras ever announced.
        self._announced: dict[str, set[str]] = collections.defaultdict(set)
        self._was_announced: dict[str, str] = {}
        self._announce_lock = threading.Lock()
        # The replicas of our cameras (the same tokens), and per camera which stream
        # frames are ours: each frame is processed by one replica (replicas.py).
        self._replicas = ReplicaSet()
        self._partitions: dict[str, StreamPartition] = {}
        self._oversize: collections.Counter[str] = collections.Counter()
        self._bad_stream: collections.Counter[str] = collections.Counter()
        #: Catch-all error replies, by the camera name asked for (tests and debugging).
        self.unserved: collections.Counter[str] = collections.Counter()
        self._record_error: OSError | None = None
        self._unrecorded = 0
        self._last_record_log = -float("inf")

    # Lifecycle ------------------------------------------------------------------------

    def __enter__(self) -> DetectionService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> DetectionService:
        """Build the detectors, open the session and declare everything.

        Raises:
            spherefast_warp.SphereFastError, ConfigError: a camera cannot be set up.
            zenoh.ZError: the session cannot be opened (e.g. the port is taken).
        """
        try:
            detectors = {c.id: self._build_detector(c) for c in self.config.cameras}
            for cam in self.config.cameras:
                h, w = (int(v) for v in detectors[cam.id].model.size_hw)
                self.frame_limits[cam.id] = self.config.max_frame_bytes or frame_limit((h, w))
                self._mask_digests[cam.id] = _digest(cam.mask)
            if self._recorder is None and self.config.record is not None:
                from .recorder import KeypointRecorder

                _keep_previous(self.config.record)
                self._recorder = KeypointRecorder(
                    self.config.record,
                    record_frames=self.config.record_frames,
                    profile=self.config.record_profile,
                )
            if self.config.foxglove_port is not None:
                from .live_view import LiveView

                self._live_view = LiveView(
                    self.config.foxglove_port, host=self.config.foxglove_host
                )
            rx_limit = max(MIN_RX_MESSAGE_BYTES, 2 * max(self.frame_limits.values()))
            self._session = zenoh.open(
                self.config.zenoh.to_zenoh(
                    default_listen=[DEFAULT_LISTEN],
                    defaults={RX_MESSAGE_KEY: rx_limit, _TIMESTAMPING_KEY: True},
                )
            )
            self.instance = self.instance or str(self._session.zid())
            self.started_ns = time.time_ns()
            for cam_id, det in detectors.items():
                self.pipelines[cam_id] = CameraPipeline(
                    cam_id,
                    det,
                    self,
                    stream_queue=self.config.stream_queue,
                    request_queue=self.config.request_queue,
                    max_pixels=self.config.max_pixels,
                )
                self._partitions[cam_id] = StreamPartition(self._replicas, cam_id, self.instance)
            self._spawn(self._control_loop, "sf-control")
            if self._recorder is not None:
                self._spawn(self._record_loop, "sf-record")
            self._announce()
            self._check_replicas()
            self._declare()
        except BaseException:
            self.close()
            raise
        log.info(
            "service %s serving cameras %s",
            self.instance,
            {c: p.detector.settings.get("device") for c, p in sorted(self.pipelines.items())},
        )
        return self

    def _build_detector(self, cam: CameraConfig) -> Any:
        """The camera's detector on the configured device, or on the CPU if allowed.

        Raises:
            DeviceError: the device is unusable and ``cpu_fallback`` is off (or the
                device already was the CPU).
        """
        device = self.config.device
        try:
            return self._factory(cam, device)
        except DeviceError as exc:
            if device == "cpu" or not self.config.cpu_fallback:
                hint = "" if device == "cpu" else " (use --device cpu, or allow --cpu-fallback)"
                raise DeviceError(f"camera {cam.id!r}: {exc}{hint}") from exc
            log.warning("camera %s: %s; falling back to the CPU", cam.id, exc)
            return self._factory(cam, "cpu")

    def _spawn(self, fn: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _announce(self) -> None:
        """Follow who announces which camera; announce this instance, its cameras and
        their ``info`` (which the clash check of a later instance reads)."""
        s = self._session
        assert s is not None  # opened by start()
        live = s.liveliness()
        self._declared.append(
            live.declare_subscriber(camera_liveliness_key("*", "*"), self._on_token, history=True)
        )
        for cam_id in self.pipelines:
            for info_key in (key(cam_id, "info"), instance_key(cam_id, "info", self.instance)):
                self._declared.append(
                    s.declare_queryable(info_key, self._on_info(cam_id, info_key), complete=True)
                )
        for leaf in ("detect", "info"):
            self._declared.append(
                s.declare_queryable(key("**", leaf), self._on_other(leaf), complete=False)
            )
        self._tokens.append(live.declare_token(liveliness_key(self.instance)))

    def _declare(self) -> None:
        s = self._session
        assert s is not None  # opened by start()
        for cam_id in self.pipelines:
            self._publishers[cam_id] = s.declare_publisher(
                key(cam_id, "keypoints"), encoding=KEYPOINTS_ENCODING
            )
            self._annotation_publishers[cam_id] = s.declare_publisher(
                key(cam_id, "annotations"), encoding=ANNOTATIONS_ENCODING
            )
            self._declared.append(
                s.declare_subscriber(key(cam_id, "image"), self._on_image(cam_id))
            )
            for detect_key in (
                key(cam_id, "detect"),
                instance_key(cam_id, "detect", self.instance),
            ):
                self._declared.append(
                    s.declare_queryable(
                        detect_key, self._on_detect(cam_id, detect_key), complete=True
                    )
                )
        self._declare_ros2()
        # Announce each camera once it is served: a client sends a request to a replica
        # as soon as it sees its token (docs/deployment.md#replicas).
        live = s.liveliness()
        for cam_id in self.pipelines:
            self._tokens.append(live.declare_token(camera_liveliness_key(cam_id, self.instance)))

    def _declare_ros2(self) -> None:
        """Cameras with a ``ros_topic``: subscribe to it and publish results as ROS 2 topics
        in rmw_zenoh's format (``<topic>/keypoints``, ``<topic>/annotations``)."""
        from .msgs import ANNOTATIONS_TYPE, COMPRESSED_IMAGE_TYPE, IMAGE_TYPE, KEYPOINTS_TYPE

        cams = [(c.id, c.ros_topic) for c in self.config.cameras if c.ros_topic]
        if not cams:
            return
        assert self._session is not None, "ROS 2 topics are declared on an open session"
        self._ros = Ros2Node(
            self._session, self.config.ros_node_name, domain_id=self.config.ros_domain_id
        )
        for cam_id, topic in cams:
            compressed = topic.endswith("/compressed")
            self._ros.create_subscription(
                topic,
                COMPRESSED_IMAGE_TYPE if compressed else IMAGE_TYPE,
                self._on_ros_image(cam_id),
            )
            self._ros_publishers[cam_id] = (
                self._ros.create_publisher(f"{topic}/keypoints", KEYPOINTS_TYPE),
                self._ros.create_publisher(f"{topic}/annotations", ANNOTATIONS_TYPE),
            )

    def _on_ros_image(self, cam_id: str) -> Callable[[zenoh.Sample], None]:
        pipe = self.pipelines[cam_id]

        def callback(sample: zenoh.Sample) -> None:
            try:
                payload, encoding, att = frame_from_sample(sample)
            except Ros2ZenohError as exc:
                log.warning("camera %s: ROS 2 image on %s: %s", cam_id, sample.key_expr, exc)
                return
            if not self._partitions[cam_id].owns(frame_key(att.sequence)):
                return  # another replica's frame
            job = Job("stream", payload, encoding=encoding, sequence=att.sequence)
            job.attachment = att.encode()
            pipe.submit_stream(job)

        return callback

    def _check_replicas(self) -> None:
        """Refuse to start if an older instance serves one of our cameras differently.

        Of two instances with the same camera id and different settings, the one that
        started later refuses (the earlier one only logs it), so exactly one keeps the id
        even when both start at once.

        Raises:
            CameraClashError: naming the camera, the other instance and the differences.
        """
        assert self._session is not None  # opened by start()
        for cam_id in self.pipelines:
            mine = self._replica_identity(cam_id)
            replies = self._session.get(
                key(cam_id, "info"),
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=_DISCOVERY_S,
            )
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    other = json.loads(reply.ok.payload.to_bytes())
                    theirs = _identity_of(other)
                    who = str(other["instance"])
                    started = int(other.get("started_ns", 0))
                    digest = str(other["settings_digest"])
                except (ValueError, KeyError, TypeError):
                    continue
                if who == self.instance:
                    continue
                diff = [] if digest == settings_digest(mine) else _differences(theirs, mine)
                if not diff and digest != settings_digest(mine):
                    diff = ["the settings digests differ"]
                if not diff:
                    log.info("camera %s: replica of instance %s (same settings)", cam_id, who)
                    continue
                text = (
                    f"camera {cam_id!r} is already served by instance {who!r} with other "
                    f"settings ({'; '.join(diff)}): give this camera another id, or the same "
                    "calibration, mask and detector settings to run a replica"
                )
                if (started, who) < (self.started_ns, self.instance):
                    raise CameraClashError(text)
                log.warning("%s (instance %s started later and should refuse)", text, who)

    def _replica_identity(self, cam_id: str) -> dict[str, Any]:
        return _identity_of(self.camera_info(cam_id))

    def wait(self, timeout: float | None = None) -> bool:
        """Block until :meth:`close` (e.g. from a signal handler); True if closed."""
        return self._stopped.wait(timeout)

    def close(self, timeout: float = 10.0) -> None:
        """Stop intake, answer what is queued, finalise the recording, close the session.

        Idempotent; safe to call from another thread than the one that started it.

        Raises:
            RecorderError: the recording could not be written completely (a full disk);
                everything else is closed first. ``serve`` then exits with status 1.
        """
        if self._closed:
            return
        self._closed = True
        if self._ros is not None:  # the ROS graph forgets the node and its topics first
            _quietly(self._ros.close)
        for obj in [*self._tokens, *reversed(self._declared)]:  # tokens first: clients see us go
            _quietly(obj.undeclare)
        self._tokens.clear()
        self._declared.clear()
        deadline = time.monotonic() + timeout
        for pipe in self.pipelines.values():
            if not pipe.close(max(0.1, deadline - time.monotonic())):
                log.warning("camera %s: workers did not stop in time", pipe.camera)
            elif hasattr(pipe.detector, "close"):
                _quietly(pipe.detector.close)
        for t in self._threads:
            (self._control if t.name == "sf-control" else self._record_q).put(None)
            t.join(max(0.1, deadline - time.monotonic()))
        record_failure: Exception | None = None
        if self._recorder is not None:
            try:
                self._recorder.close()
            except Exception as exc:  # raised below, once everything else is closed
                record_failure = exc
        if self._live_view is not None:
            _quietly(self._live_view.close)
        for pub in [*self._publishers.values(), *self._annotation_publishers.values()]:
            _quietly(pub.undeclare)
        if self._session is not None:
            _quietly(self._session.close)
        self._stopped.set()
        log.info("service %s stopped", self.instance)
        if self._record_error is not None or record_failure is not None:
            from .recorder import RecorderError

            why = self._record_error or record_failure
            raise RecorderError(
                f"the recording {self.config.record or ''} is incomplete: "
                f"{getattr(why, 'strerror', None) or why}; {self._unrecorded} answered frame(s) "
                "were not recorded; the file keeps what was written before the failure and is "
                "finalised there"
            ) from why

    # Callbacks (Zenoh threads: queue and return) ------------------------------------

    def _on_image(self, cam_id: str) -> Callable[[zenoh.Sample], None]:
        pipe = self.pipelines[cam_id]
        limit = self.frame_limits[cam_id]

        def callback(sample: zenoh.Sample) -> None:
            if len(sample.payload) > limit:  # refused before its payload is copied
                self._count_oversize(cam_id, len(sample.payload), limit)
                return
            att = None if sample.attachment is None else sample.attachment.to_bytes()
            try:
                sequence = WireAttachment.decode(att).sequence
            except CodecError as exc:
                self._count_bad_stream(cam_id, f"image sample on {sample.key_expr}: {exc}")
                return
            if not self._partitions[cam_id].owns(frame_key(sequence)):
                return  # another replica's frame: each is processed once (replicas.py)
            job = Job("stream", sample.payload, encoding=str(sample.encoding), sequence=sequence)
            job.attachment = att
            pipe.submit_stream(job)

        return callback

    def _on_detect(self, cam_id: str, detect_key: str) -> Callable[[zenoh.Query], None]:
        pipe = self.pipelines[cam_id]
        limit = self.frame_limits[cam_id]

        def callback(query: zenoh.Query) -> None:
            payload = query.payload
            if payload is None:
                self._to_control(query, ErrorCode.BAD_FRAME, "the query carries no frame payload")
                return
            if len(payload) > limit:
                self._count_oversize(cam_id, len(payload), limit)
                self._to_control(
                    query,
                    ErrorCode.TOO_LARGE,
                    f"frame payload is {len(payload)} bytes, more than the "
                    f"{limit} camera {cam_id!r} accepts",
                )
                return
            # zenoh-python's stub types Parameters.__iter__ as returning a list; it iterates pairs.
            params = dict(cast("Iterable[tuple[str, str]]", query.parameters))
            encoding = str(query.encoding) if query.encoding is not None else ""
            att = None if query.attachment is None else query.attachment.to_bytes()
            try:
                sequence = WireAttachment.decode(att).sequence
                family = reply_family(params.pop(REPLY_PARAMETER, None), encoding)
            except CodecError as exc:
                self._to_control(query, exc.code, exc.message)
                return
            job = Job(
                "request",
                payload,
                query,
                params,
                client=_client_of(query),
                encoding=encoding,
                sequence=sequence,
            )
            job.reply, job.attachment = (detect_key, family), att
            refused = pipe.submit_request(job)
            if refused is not None:
                self._to_control(query, refused, job.refusal or f"refused: {refused.value}")

        return callback

    def _on_info(self, cam_id: str, info_key: str) -> Callable[[zenoh.Query], None]:
        def callback(query: zenoh.Query) -> None:
            self._to_control(query, None, cam_id, info_key)

        return callback

    def _on_other(self, leaf: str) -> Callable[[zenoh.Query], None]:
        """The catch-all of ``spherefast/**/<leaf>``: answers what no camera's queryable
        takes (see the module docstring)."""

        def callback(query: zenoh.Query) -> None:
            selector = str(query.key_expr)
            parsed = parse_key(selector)
            if parsed is not None and parsed[2] == leaf:
                name, instance = parsed[0], parsed[1]
            else:  # not a camera id: everything between the version and the leaf
                parts = selector.split("/")
                name, instance = "/".join(parts[2:-1]) if parts[-1] == leaf else selector, None
            wildcard = "*" in selector or "$" in selector
            with self._announce_lock:
                known = set(self.pipelines) | {c for c, who in self._announced.items() if who}
                served_by = set(self._announced.get(name, ()))
                if name in self.pipelines:
                    served_by.add(self.instance)
                was = self._was_announced.get(name)
            if wildcard:
                expr = zenoh.KeyExpr(selector)
                if any(expr.intersects(zenoh.KeyExpr(key(c, leaf))) for c in known):
                    query.drop()  # the complete queryables of those cameras answer
                    return
                code, text = ErrorCode.UNKNOWN_CAMERA, f"no camera matches {selector!r}"
            elif served_by and (instance is None or instance in served_by):
                query.drop()  # its (complete) queryable answers; we only saw it too
                return
            elif (problem := camera_id_problem(name)) is not None:
                code, text = ErrorCode.BAD_REQUEST, f"camera name {name!r} {problem}"
            elif instance is not None and (served_by or was is not None):
                code, text = (
                    ErrorCode.SHUTTING_DOWN,
                    f"instance {instance!r} does not serve camera {name!r} now (served by "
                    f"{sorted(served_by) or 'none'}): it is stopping, restarting or gone; "
                    f"retry, or ask {key(name, leaf)}",
                )
            elif was is not None:
                code, text = (
                    ErrorCode.SHUTTING_DOWN,
                    f"camera {name!r} is not served now: instance {was!r} served it "
                    "and has gone (stopping or restarting); retry",
                )
            else:
                code = ErrorCode.UNKNOWN_CAMERA
                text = f"no camera {name!r} on this network (announced: {sorted(known) or 'none'})"
            self.unserved[name] += 1
            self._to_control(query, code, text)

        return callback

    def _on_token(self, sample: zenoh.Sample) -> None:
        parsed = parse_camera_liveliness(str(sample.key_expr))
        if parsed is None:
            return
        camera, instance = parsed
        with self._announce_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._announced[camera].add(instance)
                self._was_announced[camera] = instance
            else:
                self._announced[camera].discard(instance)
        self._replicas.update(camera, instance, sample.kind == zenoh.SampleKind.PUT)

    def _to_control(
        self, query: zenoh.Query, code: ErrorCode | None, text: str, reply_key: str = ""
    ) -> None:
        """Queue a reply for the control thread: ``info`` of camera ``text`` on
        ``reply_key`` (``code`` None), or an error reply."""
        try:
            self._control.put_nowait((query, code, text, reply_key))
        except queue.Full:
            # Never silence: a refusal straight from the callback. It is small, and rare
            # (the control thread is behind by _CONTROL_QUEUE replies).
            try:
                with query:
                    query.reply_err(
                        encode_error(
                            ErrorCode.BUSY,
                            f"the service is behind ({_CONTROL_QUEUE} replies "
                            "waiting); retry later",
                        ),
                        encoding=JSON_ENCODING,
                    )
            except Exception as exc:  # the querier may be gone
                log.debug("busy reply to %s failed: %s", query.key_expr, exc)

    def _count_oversize(self, cam_id: str, size: int, limit: int) -> None:
        self._oversize[cam_id] += 1
        if self._oversize[cam_id] in (1, 10, 100) or self._oversize[cam_id] % 1000 == 0:
            log.warning(
                "camera %s: refused a %d-byte frame (limit %d; %d so far)",
                cam_id,
                size,
                limit,
                self._oversize[cam_id],
            )

    # Worker-side ----------------------------------------------------------------------

    def _control_loop(self) -> None:
        while (item := self._control.get()) is not None:
            query, code, text, reply_key = item
            try:
                with query:
                    if code is None:
                        query.reply(
                            reply_key,
                            json.dumps(self.camera_info(text)).encode(),
                            encoding=JSON_ENCODING,
                            timestamp=self._timestamp(),
                        )
                    else:
                        log.warning("%s: %s: %s", query.key_expr, code.value, text)
                        query.reply_err(encode_error(code, text), encoding=JSON_ENCODING)
            except Exception:
                log.exception("replying to %s failed", query.key_expr)

    def _record_loop(self) -> None:
        while (item := self._record_q.get()) is not None:
            if self._record_error is not None:
                self._unrecorded += 1
                continue
            try:
                self._recorder.write(*item)
            except OSError as exc:  # a full disk: say it once, stop writing, keep serving
                self._record_error = exc
                self._unrecorded += 1
                log.error(
                    "recording to %s failed: %s; recording stopped (the file keeps the "
                    "frames up to its last flush), detection goes on",
                    self.config.record or "the recorder",
                    exc.strerror or exc,
                )
            except Exception as exc:  # one frame's problem: logged at most every 10 s
                self._unrecorded += 1
                now = time.monotonic()
                if now - self._last_record_log >= 10.0:
                    self._last_record_log = now
                    log.error(
                        "recording a frame failed (%d not recorded so far): %s: %s",
                        self._unrecorded,
                        type(exc).__name__,
                        exc,
                    )

    def _timestamp(self) -> zenoh.Timestamp | None:
        """A new HLC timestamp of the session (replies are not stamped by Zenoh itself)."""
        return None if self._session is None else self._session.new_timestamp()

    def deliver(self, camera: str, job: Job, msg: KeypointsMessage) -> None:
        """Pipeline sink: reply or publish the keypoints, then queue them for recording.

        A reply goes on the key the query reached (the camera's or this instance's), in
        the family asked for, with the request's attachment echoed; a stream result is
        published as ``spherefast.v1.Keypoints`` with the frame's attachment, and its
        overlay only while someone subscribes to it.
        """
        if job.kind == "request":
            reply_key, family = job.reply
            payload, encoding = encode_keypoints(msg, family)
            with job.token as query:
                query.reply(
                    reply_key,
                    payload,
                    encoding=encoding,
                    attachment=job.attachment,
                    timestamp=self._timestamp(),
                )
        else:
            payload, _ = encode_keypoints(msg, PROTOBUF)
            self._publishers[camera].put(payload, attachment=job.attachment)
            ann = self._annotation_publishers.get(camera)
            # zenoh-python's stub types matching_status as bool; it is a MatchingStatus.
            if ann is not None and cast(Any, ann.matching_status).matching:
                overlay = annotations_proto(msg.xy, msg.stamp_ns).SerializeToString()
                ann.put(overlay, attachment=job.attachment)
            if camera in self._ros_publishers:
                kp_pub, ann_pub = self._ros_publishers[camera]
                kp_pub.publish(encode_keypoints_cdr(msg))
                ann_pub.publish(encode_annotations_cdr(msg.xy, msg.stamp_ns))
        if self._recorder is not None:
            if self._record_error is not None:
                self._unrecorded += 1
            else:
                self._record_q.put((camera, job.frame, msg, job.kps, time.time_ns()))
        if self._live_view is not None:  # never waits: drops its oldest frame when behind
            self._live_view.write(camera, job.frame, msg, job.kps, time.time_ns())

    def fail(self, camera: str, job: Job, code: ErrorCode, message: str) -> None:
        """Pipeline sink: an error reply for a request, a log line for a stream frame."""
        log.warning("camera %s: %s %s: %s", camera, job.kind, code.value, message)
        if job.kind == "request":
            with job.token as query:
                query.reply_err(encode_error(code, message), encoding=JSON_ENCODING)

    def _count_bad_stream(self, cam_id: str, message: str) -> None:
        """A stream sample refused before the pipeline (a bad attachment)."""
        self._bad_stream[cam_id] += 1
        if self._bad_stream[cam_id] in (1, 10, 100) or self._bad_stream[cam_id] % 1000 == 0:
            log.warning("camera %s: %s (%d so far)", cam_id, message, self._bad_stream[cam_id])

    def camera_info(self, cam_id: str) -> dict[str, Any]:
        """What ``spherefast/v1/<camera>/info`` returns (JSON-serialisable)."""
        pipe = self.pipelines[cam_id]
        det = pipe.detector
        info = {
            "camera": cam_id,
            "instance": self.instance,
            "version": __version__,
            "started_ns": self.started_ns,
            "model": det.model.params(),
            "image_size_hw": list(pipe.size_hw),
            "detector": dict(det.settings),
            "valid_region": None
            if getattr(det, "valid_region", None) is None
            else det.valid_region.describe(),
            "mask_sha256": self._mask_digests.get(cam_id),
            "stats": self._stats(cam_id),
            "limits": {
                "max_pixels": self.config.max_pixels,
                "max_frame_bytes": self.frame_limits.get(cam_id),
                "stream_queue": self.config.stream_queue,
                "request_queue": self.config.request_queue,
            },
            "wire": {
                "version": VERSION,
                "frames": list(FRAME_ENCODINGS),
                "replies": [KEYPOINTS_ENCODING, KEYPOINTS_CDR_ENCODING],
                "attachment_bytes": ATTACHMENT_SIZE,
            },
        }
        info["settings_digest"] = settings_digest(_identity_of(info))
        return info

    def _stats(self, cam_id: str) -> dict[str, Any]:
        stats: dict[str, Any] = self.pipelines[cam_id].stats()
        if self._oversize[cam_id]:
            stats["errors.too_large"] = stats.get("errors.too_large", 0) + self._oversize[cam_id]
        if self._recorder is not None:
            stats["unrecorded"] = self._unrecorded
        if cam_id in self._partitions:  # stream frames left to another replica
            stats["stream_other_replica"] = self._partitions[cam_id].others
        return stats


def _client_of(query: zenoh.Query) -> str:
    """The querier's Zenoh session id when the query says (its source info), else ""."""
    try:
        info = query.source_info
        return "" if info is None else str(info.source_id.zid)
    except Exception:  # an older zenoh-python, or no source info
        return ""


def settings_digest(identity: dict[str, Any]) -> str:
    """SHA-256 of what replicas must share (:func:`_identity_of`: calibration, image size,
    mask and detector settings), as canonical JSON: equal digests, equal answers."""
    text = json.dumps(identity, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _digest(path: Path | None) -> str | None:
    if path is None:
        return None
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _identity_of(info: dict[str, Any]) -> dict[str, Any]:
    """What replicas must share: model, image size, mask and detector settings."""
    out = {
        "model": info["model"],
        "image_size_hw": list(info["image_size_hw"]),
        "mask_sha256": info.get("mask_sha256"),
    }
    for k, v in info["detector"].items():
        if k not in _REPLICA_FREE_KEYS:
            out[f"detector.{k}"] = v
    return out


def _differences(theirs: dict[str, Any], mine: dict[str, Any]) -> list[str]:
    """``"threshold: 20 there, 25 here"`` for each differing entry (a few at most; the
    calibration and the build options first: a ring differs in the options it resolves)."""
    out = []
    first = {"model", *(f"detector.{k}" for k in BUILD_KEYS)}
    for k in sorted(set(theirs) | set(mine), key=lambda k: (k not in first, k)):
        if theirs.get(k) != mine.get(k):
            name = k.removeprefix("detector.")
            there, here = theirs.get(k), mine.get(k)
            if k == "model":
                out.append("the calibration differs")
            else:
                out.append(f"{name}: {there!r} there, {here!r} here")
    return out[:4]


def _keep_previous(path: Path) -> None:
    """Move an existing recording to ``<stem>.<n><suffix>`` rather than overwrite it.

    A service restarted with the same ``--record`` (by hand, or by systemd after a crash)
    would otherwise truncate the previous run's file, which is all that is left of the
    frames it answered before it died.
    """
    if not path.exists() or path.stat().st_size == 0:
        return
    for i in itertools.count(1):
        kept = path.with_name(f"{path.stem}.{i}{path.suffix}")
        if not kept.exists():
            os.replace(path, kept)
            log.warning("recording %s exists: moved it to %s", path, kept.name)
            return


def _quietly(fn: Callable[[], Any]) -> None:
    try:
        fn()
    except Exception as exc:  # shutdown must go on whatever one part says
        log.debug("during shutdown: %s", exc)
