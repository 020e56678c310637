"""The Zenoh side of the detection service: one session, its declarations, its threads.

Key expressions (``<camera>`` is a configured camera id; built by :mod:`spherefast_service.keys`):

* ``spherefast/<camera>/image``: subscribed; frames to detect on (the stream path);
* ``spherefast/<camera>/keypoints``: published, one result per processed stream frame;
* ``spherefast/<camera>/detect``: queryable; payload a frame, reply its keypoints;
  selector parameters override the detector's per-frame options for that request
  (``threshold``, ``n``, ...: :data:`spherefast_warp.config.FRAME_KEYS`);
* ``spherefast/<camera>/info``: queryable; JSON with the model, size, settings, counters;
* ``spherefast/*/detect`` and ``spherefast/*/info``: non-complete catch-alls that answer
  ``unknown_camera`` for cameras no instance serves (Zenoh routes a query to a complete
  queryable when one exists, so instances never answer for each other's cameras);
* liveliness token ``spherefast/service/<instance>``.

Callbacks never block and never call Zenoh: they queue work for a camera's pipeline or
for the control thread, which sends the replies that need no detector (errors, info).
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from spherefast_warp import __version__
from spherefast_warp.errors import DeviceError

from .codec import ErrorCode, encode_error
from .codec.frames import FRAME_VERSION
from .codec.keypoints import KEYPOINTS_VERSION
from .config import DEFAULT_LISTEN, CameraConfig, ServiceConfig
from .keys import key, liveliness_key
from .pipeline import CameraPipeline, Job

log = logging.getLogger("spherefast.service")

_CONTROL_QUEUE = 1024


def build_detector(cam: CameraConfig, device: str | None) -> Any:
    """The default detector factory: ``SphereFast`` from the camera's files and options.

    Raises:
        spherefast_warp.SphereFastError: bad calibration, mask, option or device.
    """
    from spherefast_warp import SphereFast
    from spherefast_warp.camera import load
    from spherefast_warp.masks import load_mask

    model = load(cam.calibration)
    mask = None if cam.mask is None else load_mask(cam.mask, model.size_hw)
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
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self.pipelines: dict[str, CameraPipeline] = {}
        self._control: queue.Queue[Any] = queue.Queue(maxsize=_CONTROL_QUEUE)
        self._record_q: queue.Queue[Any] = queue.Queue(maxsize=256)
        self._threads: list[threading.Thread] = []
        self._stopped = threading.Event()
        self._closed = False
        self.instance = config.instance or ""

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
            if self._recorder is None and self.config.record is not None:
                from .recorder import KeypointRecorder

                _keep_previous(self.config.record)
                self._recorder = KeypointRecorder(
                    self.config.record, record_frames=self.config.record_frames
                )
            self._session = zenoh.open(self.config.zenoh.to_zenoh(default_listen=[DEFAULT_LISTEN]))
            self.instance = self.instance or str(self._session.zid())
            for cam_id, det in detectors.items():
                self.pipelines[cam_id] = CameraPipeline(
                    cam_id,
                    det,
                    self,
                    stream_queue=self.config.stream_queue,
                    request_queue=self.config.request_queue,
                    max_pixels=self.config.max_pixels,
                )
            self._spawn(self._control_loop, "sf-control")
            if self._recorder is not None:
                self._spawn(self._record_loop, "sf-record")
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

    def _declare(self) -> None:
        s = self._session
        for cam_id in self.pipelines:
            self._publishers[cam_id] = s.declare_publisher(key(cam_id, "keypoints"))
            self._declared += [
                s.declare_subscriber(key(cam_id, "image"), self._on_image(cam_id)),
                s.declare_queryable(key(cam_id, "detect"), self._on_detect(cam_id), complete=True),
                s.declare_queryable(key(cam_id, "info"), self._on_info(cam_id), complete=True),
            ]
        for leaf in ("detect", "info"):
            self._declared.append(
                s.declare_queryable(key("*", leaf), self._on_other, complete=False)
            )
        self._declared.append(s.liveliness().declare_token(liveliness_key(self.instance)))

    def wait(self, timeout: float | None = None) -> bool:
        """Block until :meth:`close` (e.g. from a signal handler); True if closed."""
        return self._stopped.wait(timeout)

    def close(self, timeout: float = 10.0) -> None:
        """Stop intake, answer what is queued, finalise the recording, close the session.

        Idempotent; safe to call from another thread than the one that started it.
        """
        if self._closed:
            return
        self._closed = True
        for obj in reversed(self._declared):  # liveliness first: clients see us go
            _quietly(obj.undeclare)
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
        if self._recorder is not None:
            _quietly(self._recorder.close)
        for pub in self._publishers.values():
            _quietly(pub.undeclare)
        if self._session is not None:
            _quietly(self._session.close)
        self._stopped.set()
        log.info("service %s stopped", self.instance)

    # Callbacks (Zenoh threads: queue and return) ------------------------------------

    def _on_image(self, cam_id: str) -> Callable[[zenoh.Sample], None]:
        pipe = self.pipelines[cam_id]

        def callback(sample: zenoh.Sample) -> None:
            pipe.submit_stream(Job("stream", sample.payload))

        return callback

    def _on_detect(self, cam_id: str) -> Callable[[zenoh.Query], None]:
        pipe = self.pipelines[cam_id]

        def callback(query: zenoh.Query) -> None:
            if query.payload is None:
                self._to_control(query, ErrorCode.BAD_FRAME, "the query carries no frame payload")
                return
            params = dict(query.parameters)
            refused = pipe.submit_request(Job("request", query.payload, query, params))
            if refused is not None:
                why = {
                    ErrorCode.BUSY: f"camera {cam_id!r} has {self.config.request_queue} "
                    "requests in flight",
                    ErrorCode.SHUTTING_DOWN: "the service is stopping",
                }
                self._to_control(query, refused, why[refused])

        return callback

    def _on_info(self, cam_id: str) -> Callable[[zenoh.Query], None]:
        def callback(query: zenoh.Query) -> None:
            self._to_control(query, None, cam_id)

        return callback

    def _on_other(self, query: zenoh.Query) -> None:
        parts = str(query.key_expr).split("/")
        camera = parts[1] if len(parts) == 3 else str(query.key_expr)
        if camera in self.pipelines or "*" in camera or "$" in camera:
            query.drop()  # a complete queryable answers (every camera, for a wildcard query)
            return
        self._to_control(
            query,
            ErrorCode.UNKNOWN_CAMERA,
            f"no camera {camera!r} on this service (serves {sorted(self.pipelines)})",
        )

    def _to_control(self, query: zenoh.Query, code: ErrorCode | None, text: str) -> None:
        try:
            self._control.put_nowait((query, code, text))
        except queue.Full:
            log.warning("control queue full: dropping a query on %s", query.key_expr)
            query.drop()

    # Worker-side ----------------------------------------------------------------------

    def _control_loop(self) -> None:
        while (item := self._control.get()) is not None:
            query, code, text = item
            try:
                with query:
                    if code is None:
                        query.reply(key(text, "info"), json.dumps(self.camera_info(text)).encode())
                    else:
                        log.warning("%s: %s: %s", query.key_expr, code.value, text)
                        query.reply_err(encode_error(code, text))
            except Exception:
                log.exception("replying to %s failed", query.key_expr)

    def _record_loop(self) -> None:
        while (item := self._record_q.get()) is not None:
            try:
                self._recorder.write(*item)
            except Exception:
                log.exception("recording a frame failed")

    def deliver(self, camera: str, job: Job, payload: bytes) -> None:
        """Pipeline sink: reply or publish the keypoints, then queue them for recording."""
        if job.kind == "request":
            with job.token as query:
                query.reply(key(camera, "detect"), payload)
        else:
            self._publishers[camera].put(payload)
        if self._recorder is not None:
            self._record_q.put((camera, job.frame, payload, job.kps, time.time_ns()))

    def fail(self, camera: str, job: Job, code: ErrorCode, message: str) -> None:
        """Pipeline sink: an error reply for a request, a log line for a stream frame."""
        log.warning("camera %s: %s %s: %s", camera, job.kind, code.value, message)
        if job.kind == "request":
            with job.token as query:
                query.reply_err(encode_error(code, message))

    def camera_info(self, cam_id: str) -> dict[str, Any]:
        """What ``spherefast/<camera>/info`` returns (JSON-serialisable)."""
        pipe = self.pipelines[cam_id]
        det = pipe.detector
        return {
            "camera": cam_id,
            "instance": self.instance,
            "version": __version__,
            "model": det.model.params(),
            "image_size_hw": list(pipe.size_hw),
            "detector": dict(det.settings),
            "stats": pipe.stats(),
            "limits": {
                "max_pixels": self.config.max_pixels,
                "stream_queue": self.config.stream_queue,
                "request_queue": self.config.request_queue,
            },
            "wire": {"frame_version": FRAME_VERSION, "keypoints_version": KEYPOINTS_VERSION},
        }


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
