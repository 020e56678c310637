"""The per-camera work pipeline: intake queues, decode, detect, encode, on worker threads.

Zenoh callbacks only call :meth:`CameraPipeline.submit_request` /
:meth:`CameraPipeline.submit_stream`, which append to a queue and return at once. Three
threads per camera then overlap the stages, so the detector is fed while the previous
result is still being encoded and sent::

    requests (FIFO, bounded: full -> busy) --+
                                             +--> prepare --> detect --> finish --> sink
    stream (ring, newest N kept: drops counted) -+   (decode,     (one      (encode,
                                                      validate)   detector)  reply/publish)

The pipeline knows nothing of Zenoh: results and errors go to a :class:`Sink`.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

from spherefast_warp import DetectorConfig
from spherefast_warp.config import BUILD_KEYS, FRAME_KEYS
from spherefast_warp.errors import ImageShapeError, ParameterError

from .codec import CodecError, ErrorCode, Frame, decode_frame, encode_keypoints

log = logging.getLogger("spherefast.service")

_STOP = object()


@dataclass
class Job:
    """One frame on its way through the pipeline.

    Attributes:
        kind: ``"request"`` (a query waiting for its reply) or ``"stream"``.
        payload: the frame payload (bytes, or anything with ``to_bytes()``).
        token: opaque to the pipeline (the node's Zenoh query); handed back to the sink.
        params: selector parameters as strings: per-frame detector overrides
            (``threshold``, ``n``, ...: ``spherefast_warp.config.FRAME_KEYS``).
        received: ``time.perf_counter()`` when the callback queued it.
    """

    kind: str
    payload: Any
    token: Any = None
    params: dict[str, str] = field(default_factory=dict)
    received: float = field(default_factory=time.perf_counter)
    frame: Frame | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    kps: Any = None
    timing: dict[str, float] = field(default_factory=dict)


class Sink(Protocol):
    """Where finished jobs go (implemented by the Zenoh node)."""

    def deliver(self, camera: str, job: Job, payload: bytes) -> None:
        """Send a result (reply to the query, or publish it) and record it."""

    def fail(self, camera: str, job: Job, code: ErrorCode, message: str) -> None:
        """Report a failed job (an error reply for a request; a log line for a stream)."""


class _RateLimitedLog:
    """Log an event at most once per ``interval`` seconds, with the count since."""

    def __init__(self, interval: float = 1.0) -> None:
        self.interval = interval
        self._last = -float("inf")
        self._pending = 0

    def __call__(self, msg: str, *args: Any) -> None:
        self._pending += 1
        now = time.monotonic()
        if now - self._last >= self.interval:
            log.warning(msg + " (%d since last report)", *args, self._pending)
            self._last, self._pending = now, 0


class CameraPipeline:
    """Queues and worker threads of one camera, around one detector built once.

    Args:
        camera: the camera id (for logs and the sink).
        detector: a ``SphereFast`` (``detect``, ``settings``, ``model.size_hw``).
        sink: receives results and errors.
        stream_queue: newest stream frames kept; older ones are dropped and counted.
        request_queue: requests in flight (queued or being processed) before new ones
            are refused with ``busy``.
        max_pixels: frame size cap, checked before decoding.
    """

    def __init__(
        self,
        camera: str,
        detector: Any,
        sink: Sink,
        *,
        stream_queue: int = 2,
        request_queue: int = 16,
        max_pixels: int = 1 << 26,
    ) -> None:
        self.camera = camera
        self.detector = detector
        self.sink = sink
        self.max_pixels = max_pixels
        self.size_hw = tuple(int(v) for v in detector.model.size_hw)
        self._settings = dict(detector.settings)
        self._requests: collections.deque[Job] = collections.deque()
        self._request_cap = request_queue
        self._in_flight = 0
        self._stream: collections.deque[Job] = collections.deque(maxlen=stream_queue)
        self._cond = threading.Condition()
        self._closing = False
        self._prefer_stream = False
        # One frame of hand-over is enough to overlap decode with detect; more would only
        # delay the newest stream frame.
        self._to_detect: queue.Queue[Any] = queue.Queue(maxsize=1)
        self._to_finish: queue.Queue[Any] = queue.Queue(maxsize=4)
        self._stats_lock = threading.Lock()
        self._stats: collections.Counter[str] = collections.Counter()
        self._log_drop = _RateLimitedLog()
        self._threads = [
            threading.Thread(target=fn, name=f"sf-{camera}-{fn.__name__.strip('_')}", daemon=True)
            for fn in (self._prepare_loop, self._detect_loop, self._finish_loop)
        ]
        for t in self._threads:
            t.start()

    # Intake (called from Zenoh callbacks: never blocks) ----------------------------------

    def submit_request(self, job: Job) -> ErrorCode | None:
        """Queue a request; returns ``BUSY`` / ``SHUTTING_DOWN`` instead if it is refused."""
        with self._cond:
            if self._closing:
                return ErrorCode.SHUTTING_DOWN
            if self._in_flight >= self._request_cap:
                self._count("busy")
                return ErrorCode.BUSY
            self._in_flight += 1
            self._requests.append(job)
            self._count("requests")
            self._cond.notify()
        return None

    def submit_stream(self, job: Job) -> None:
        """Queue a stream frame, dropping the oldest queued one if the ring is full."""
        with self._cond:
            if self._closing:
                return
            if len(self._stream) == self._stream.maxlen:
                self._count("stream_dropped")
                self._log_drop("camera %s: stream behind, dropped the oldest frame", self.camera)
            self._stream.append(job)
            self._count("stream_frames")
            self._cond.notify()

    def stats(self) -> dict[str, int]:
        """Counters: requests, busy, stream_frames, stream_dropped, processed, errors, ..."""
        with self._stats_lock:
            out = dict(self._stats)
        with self._cond:
            out["requests_in_flight"] = self._in_flight
            out["pending_stream"] = len(self._stream)
        return out

    def _count(self, key: str, n: int = 1) -> None:
        with self._stats_lock:
            self._stats[key] += n

    # Stages -------------------------------------------------------------------------

    def _next_job(self) -> Job | None:
        with self._cond:
            while not (self._requests or self._stream or self._closing):
                self._cond.wait()
            # Alternate when both have work, so neither path starves the other.
            use_stream = self._stream and (self._prefer_stream or not self._requests)
            if use_stream:
                self._prefer_stream = False
                return self._stream.popleft()
            if self._requests:
                self._prefer_stream = True
                return self._requests.popleft()
            return None  # closing and drained

    def _prepare_loop(self) -> None:
        while (job := self._next_job()) is not None:
            try:
                self._prepare(job)
            except CodecError as exc:
                self._fail(job, exc.code, exc.message)
                continue
            except Exception as exc:  # a decoder fault must not kill the camera's worker
                log.exception("camera %s: preparing a frame failed", self.camera)
                self._fail(job, ErrorCode.INTERNAL, f"decoding failed: {type(exc).__name__}: {exc}")
                continue
            self._to_detect.put(job)
        self._to_detect.put(_STOP)

    def _prepare(self, job: Job) -> None:
        start = time.perf_counter()
        job.timing["queue_s"] = start - job.received
        payload = job.payload if isinstance(job.payload, bytes) else job.payload.to_bytes()
        job.overrides = self._parse_params(job.params)
        job.frame = decode_frame(payload, max_pixels=self.max_pixels)
        h, w = job.frame.image.shape[:2]
        if (h, w) != self.size_hw:
            raise CodecError(
                ErrorCode.SIZE_MISMATCH,
                f"frame is {w}x{h} but camera {self.camera!r} is calibrated for "
                f"{self.size_hw[1]}x{self.size_hw[0]}",
            )
        job.payload = None  # the decoded image is all that is needed from here on
        job.timing["decode_s"] = time.perf_counter() - start

    def _parse_params(self, params: dict[str, str]) -> dict[str, Any]:
        """The request's per-frame overrides, parsed by the detector's configuration.

        Raises:
            CodecError: ``bad_request`` for an unknown or build option or a bad value.
        """
        given = {k: v for k, v in params.items() if not k.startswith("_")}  # not Zenoh's own
        try:
            if set(given) & set(BUILD_KEYS):
                DetectorConfig().with_frame(**given)  # raises, saying why they cannot change
            return DetectorConfig.frame_overrides(given)
        except ParameterError as exc:
            raise CodecError(ErrorCode.BAD_REQUEST, str(exc)) from None

    def _settings_for(self, overrides: dict[str, Any]) -> dict[str, Any]:
        """The settings a result reports: the detector's, with this request's overrides
        resolved as the detector resolves them (``ring="auto"`` follows a per-call n)."""
        config = getattr(self.detector, "config", None)
        if not overrides or not isinstance(config, DetectorConfig):
            return {**self._settings, **overrides}
        resolved = config.with_frame(**overrides).resolved().to_dict()
        changed = {k: resolved[k] for k in (*FRAME_KEYS, "ring", "rc", "k")}
        return {k: changed.get(k, v) for k, v in self._settings.items()}

    def _detect_loop(self) -> None:
        while (job := self._to_detect.get()) is not _STOP:
            start = time.perf_counter()
            try:
                job.kps = self.detector.detect(job.frame.image, **job.overrides)
            except ParameterError as exc:
                self._fail(job, ErrorCode.BAD_REQUEST, str(exc))
                continue
            except ImageShapeError as exc:
                self._fail(job, ErrorCode.BAD_FRAME, str(exc))
                continue
            except Exception as exc:  # a detector fault must not kill the camera's worker
                log.exception("camera %s: detect failed", self.camera)
                self._fail(job, ErrorCode.INTERNAL, f"detect failed: {type(exc).__name__}: {exc}")
                continue
            job.timing["detect_s"] = time.perf_counter() - start
            self._to_finish.put(job)
        self._to_finish.put(_STOP)

    def _finish_loop(self) -> None:
        while (job := self._to_finish.get()) is not _STOP:
            try:
                settings = self._settings_for(job.overrides)
                job.timing["total_s"] = time.perf_counter() - job.received
                frame = job.frame
                payload = encode_keypoints(
                    job.kps,
                    frame_id=frame.frame_id,
                    sequence=frame.sequence,
                    stamp_ns=frame.stamp_ns,
                    settings=settings,
                    timing=job.timing,
                )
                self.sink.deliver(self.camera, job, payload)
                self._count("processed")
                self._release(job)
            except Exception as exc:
                log.exception("camera %s: sending a result failed", self.camera)
                self._fail(job, ErrorCode.INTERNAL, f"sending the result failed: {exc}")

    def _fail(self, job: Job, code: ErrorCode, message: str) -> None:
        self._count(f"errors.{code.value}")
        try:
            self.sink.fail(self.camera, job, code, message)
        except Exception:
            log.exception("camera %s: reporting an error failed", self.camera)
        self._release(job)

    def _release(self, job: Job) -> None:
        if job.kind == "request":
            with self._cond:
                self._in_flight -= 1

    # Shutdown -----------------------------------------------------------------------

    def close(self, timeout: float = 10.0) -> bool:
        """Refuse new work, finish everything queued, stop the threads.

        Returns:
            True if every thread stopped within ``timeout`` seconds.
        """
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        deadline = time.monotonic() + timeout
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        return not any(t.is_alive() for t in self._threads)
