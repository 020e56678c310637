"""The per-camera work pipeline: intake queues, decode, detect, encode, on worker threads.

Zenoh callbacks only call :meth:`CameraPipeline.submit_request` /
:meth:`CameraPipeline.submit_stream`, which append to a queue and return at once. Three
threads per camera then overlap the stages, so the detector is fed while the previous
result is still being encoded and sent::

    requests (one FIFO per client, round-robin;  --+
      bounded, shared max-min: full -> busy)       +--> prepare --> ready --> detect --> finish
    stream (ring, newest N kept: drops counted)  --+   (decode,    (up to    (batch)   (encode,
                                                         validate)  batch_max)          reply)

**Fair share.** Requests wait in one FIFO per client, taken round-robin, and share the
``request_queue`` slots max-min (:mod:`.request_queue`): when the queue is full, a client
with fewer requests in flight than another takes the slot of the other's newest request
not yet being detected (that one is answered ``busy``).

**Batching.** When the detect stage frees up it takes every ready frame with the same
per-frame overrides (up to ``batch_max``; all frames of a camera have its size) and
calls ``detector.detect_batch`` on them (CUDA overlaps them on several streams). It never
waits for a batch to fill: a lone request is detected as soon as it is decoded. Each
request still gets its own result, byte for byte what ``detect`` gives, or its own error.

**Frame memory.** The decoded image is a read-only view of the payload's ``bytes`` where
the image encoding allows (mono8, bgr8 of packed rows; :mod:`.codec.frames`); ``bytes`` never
change, so the view is safe for as long as anything holds it (the recorder, after the
reply). The detector copies it into its pinned staging buffer (CUDA) or reads it in
place (CPU) inside ``detect``/``detect_batch``, before they return.

The pipeline knows nothing of Zenoh: results (:class:`~.codec.KeypointsMessage` values;
the sink encodes them for its wire) and errors go to a :class:`Sink`.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from collections.abc import Hashable
from dataclasses import dataclass, field
from typing import Any, Protocol

from spherefast_warp import DetectorConfig, SphereFast
from spherefast_warp.config import BUILD_KEYS, FRAME_KEYS
from spherefast_warp.errors import ImageShapeError, ParameterError
from spherefast_warp.features import describe as describe_keypoints

from .codec import (
    RAW_ENCODING,
    CodecError,
    ErrorCode,
    Frame,
    KeypointsMessage,
    decode_frame,
    keypoints_message,
)
from .request_queue import FairRequestQueue

log = logging.getLogger("spherefast.service")

_STOP = object()
#: Selector parameter asking for sphere descriptors with the keypoints (``describe=true``):
#: the result's ``scales``, ``angles``, ``descriptors`` and ``descriptor`` are filled, and
#: keypoints whose patch leaves the field of view are left out (the descriptor's rim rule).
DESCRIBE_PARAMETER = "describe"
_TRUE, _FALSE = ("", "true", "1", "yes", "on"), ("false", "0", "no", "off")
#: Frames one ``detect_batch`` call takes at most (and decoded frames kept ready for it).
DEFAULT_BATCH_MAX = 8


@dataclass
class Job:
    """One frame on its way through the pipeline.

    Attributes:
        kind: ``"request"`` (a query waiting for its reply) or ``"stream"``.
        payload: the frame payload (bytes, or anything with ``to_bytes()``): an image
            message (:mod:`.codec.frames`).
        token: opaque to the pipeline (the node's Zenoh query); handed back to the sink.
        params: selector parameters as strings: per-frame detector overrides
            (``threshold``, ``n``, ...: ``spherefast_warp.config.FRAME_KEYS``).
        client: who sent a request (any hashable; ``""``: a client that did not say):
            the unit of the fair share (:mod:`.request_queue`).
        received: ``time.perf_counter()`` when the callback queued it.
        refusal: why :meth:`CameraPipeline.submit_request` refused it (for the reply).
        encoding: the payload's Zenoh encoding (one of ``codec.FRAME_ENCODINGS``).
        sequence: the sender's frame counter (from the attachment), echoed in the result.
        attachment: opaque to the pipeline: the frame's attachment (the node echoes it).
        reply: opaque to the pipeline: how the sink answers a request (the node's reply
            key and encoding).
    """

    kind: str
    payload: Any
    token: Any = None
    params: dict[str, str] = field(default_factory=dict)
    client: Hashable = ""
    received: float = field(default_factory=time.perf_counter)
    refusal: str = ""
    frame: Frame | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    kps: Any = None
    timing: dict[str, float] = field(default_factory=dict)
    encoding: str = RAW_ENCODING
    sequence: int = 0
    attachment: bytes | None = None
    reply: Any = None
    describe: bool = False

    def batch_key(self) -> tuple:
        """Jobs with equal keys may share one ``detect_batch`` call."""
        return tuple(sorted(self.overrides.items()))


class Sink(Protocol):
    """Where finished jobs go (implemented by the Zenoh node)."""

    def deliver(self, camera: str, job: Job, msg: KeypointsMessage) -> None:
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
        detector: a ``SphereFast`` (``detect``, ``settings``, ``model.size_hw``; and
            ``detect_batch``, else batches are detected frame by frame).
        sink: receives results and errors.
        stream_queue: newest stream frames kept; older ones are dropped and counted.
        request_queue: requests in flight (queued or being processed) before new ones
            are refused with ``busy``.
        batch_max: most frames per ``detect_batch`` call (1: no batching).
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
        batch_max: int = DEFAULT_BATCH_MAX,
        max_pixels: int = 1 << 26,
    ) -> None:
        self.camera = camera
        self.detector = detector
        self.sink = sink
        self.max_pixels = max_pixels
        self.batch_max = max(1, int(batch_max))
        self.size_hw = tuple(int(v) for v in detector.model.size_hw)
        self._settings = dict(detector.settings)
        self._requests = FairRequestQueue(request_queue)
        self._evicted: collections.deque[Job] = collections.deque()  # to answer busy
        self._stream: collections.deque[Job] = collections.deque(maxlen=stream_queue)
        # One lock, two conditions: the prepare stage waits for intake (and for room in
        # the ready list), the detect stage for ready frames.
        self._lock = threading.Lock()
        self._intake = threading.Condition(self._lock)
        self._ready_cv = threading.Condition(self._lock)
        self._ready: collections.deque[Job] = collections.deque()
        self._ready_streams = 0
        self._prepared_all = False
        self._closing = False
        self._prefer_stream = False
        self._to_finish: queue.Queue[Any] = queue.Queue(maxsize=2 * self.batch_max)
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
        """Queue a request; returns ``BUSY`` / ``SHUTTING_DOWN`` instead if it is refused
        (then ``job.refusal`` says why, for the error reply).

        When the queue is full, a heavier client's newest request not yet being
        detected may give its slot up to this one (it is answered ``busy`` by a worker).
        """
        with self._lock:
            if self._closing:
                job.refusal = "the service is stopping"
                return ErrorCode.SHUTTING_DOWN
            admitted = self._requests.admit(job.client, job)
            if not admitted and (victim := self._evict_for(job.client)) is not None:
                victim.refusal = (
                    f"camera {self.camera!r} has {self._requests.capacity} requests in flight "
                    "and this client holds more of them than another that asked"
                )
                self._evicted.append(victim)
                admitted = self._requests.admit(job.client, job)
            if admitted:
                self._count("requests")
                self._intake.notify()
                return None
        self._count("busy")
        job.refusal = f"camera {self.camera!r} has {self._requests.capacity} requests in flight"
        return ErrorCode.BUSY

    def _evict_for(self, client: Hashable) -> Job | None:
        """Free a slot for ``client``: the newest request of a heavier client that is
        queued or decoded but not yet being detected, removed (lock held)."""
        for heavy in self._requests.heavier_than(client):
            victim = self._requests.remove_newest(heavy)
            if victim is not None:
                return victim
            for i in range(len(self._ready) - 1, -1, -1):
                job = self._ready[i]
                if job.kind == "request" and job.client == heavy:
                    del self._ready[i]
                    self._requests.release(heavy)
                    return job
        return None

    def submit_stream(self, job: Job) -> None:
        """Queue a stream frame, dropping the oldest queued one if the ring is full."""
        with self._lock:
            if self._closing:
                return
            if len(self._stream) == self._stream.maxlen:
                self._count("stream_dropped")
                self._log_drop("camera %s: stream behind, dropped the oldest frame", self.camera)
            self._stream.append(job)
            self._count("stream_frames")
            self._intake.notify()

    def stats(self) -> dict[str, int]:
        """Counters: requests, busy (busy.evicted: of them, queued requests that gave
        their slot to a lighter client), stream_frames, stream_dropped, processed,
        errors.<code>, batches and batched_frames (frames detected in batches of two or
        more), requests_in_flight, clients_in_flight, pending_stream, ready (frames
        decoded and waiting for the detector)."""
        with self._stats_lock:
            out = dict(self._stats)
        with self._lock:
            out["requests_in_flight"] = self._requests.in_flight
            out["clients_in_flight"] = self._requests.clients
            out["pending_stream"] = len(self._stream)
            out["ready"] = len(self._ready)
        return out

    def _count(self, key: str, n: int = 1) -> None:
        with self._stats_lock:
            self._stats[key] += n

    # Prepare ------------------------------------------------------------------------

    def _next_job(self) -> Job | None:
        """The next job to decode (None: closing and drained), or one that gave up its
        slot to answer ``busy``. Requests may be decoded ahead of the detector up to
        ``batch_max``, to batch them; a stream frame only when no other waits ready, so
        a newer one can still replace it in the ring."""
        with self._intake:
            while True:
                if self._evicted:
                    return self._evicted.popleft()
                room = len(self._ready) < self.batch_max
                request = room and len(self._requests) > 0
                stream = room and self._ready_streams == 0 and len(self._stream) > 0
                # Alternate when both have work, so neither path starves the other.
                if stream and (self._prefer_stream or not request):
                    self._prefer_stream = False
                    return self._stream.popleft()
                if request:
                    self._prefer_stream = True
                    return self._requests.pop()[1]
                if self._closing and not self._requests and not self._stream:
                    return None
                self._intake.wait()

    def _prepare_loop(self) -> None:
        while (job := self._next_job()) is not None:
            if job.refusal:  # gave its slot up (already released) to a lighter client
                self._count("busy")
                self._count("busy.evicted")
                self._report(job, ErrorCode.BUSY, job.refusal)
                continue
            try:
                self._prepare(job)
            except CodecError as exc:
                self._fail(job, exc.code, exc.message)
                continue
            except Exception as exc:  # a decoder fault must not kill the camera's worker
                log.exception("camera %s: preparing a frame failed", self.camera)
                self._fail(job, ErrorCode.INTERNAL, f"decoding failed: {type(exc).__name__}: {exc}")
                continue
            with self._lock:
                self._ready.append(job)
                self._ready_streams += job.kind == "stream"
                self._ready_cv.notify()
        with self._lock:
            self._prepared_all = True
            self._ready_cv.notify()

    def _prepare(self, job: Job) -> None:
        start = time.perf_counter()
        job.timing["queue_s"] = start - job.received
        payload = job.payload
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            # Zenoh's ZBytes (and its shared-memory ZShm) exposes no buffer to view in
            # zenoh-python 1.10: this is the one host copy of the frame before the detector.
            payload = payload.to_bytes()
        job.describe = _describe_flag(job.params)
        job.overrides = self._parse_params(job.params)
        job.frame = decode_frame(
            payload, job.encoding, sequence=job.sequence, max_pixels=self.max_pixels
        )
        h, w = job.frame.image.shape[:2]
        if (h, w) != self.size_hw:
            raise CodecError(
                ErrorCode.SIZE_MISMATCH,
                f"frame is {w}x{h} but camera {self.camera!r} is calibrated for "
                f"{self.size_hw[1]}x{self.size_hw[0]}",
            )
        job.payload = None  # the decoded frame (a view of the bytes) is all that is needed
        job.timing["decode_s"] = time.perf_counter() - start

    def _parse_params(self, params: dict[str, str]) -> dict[str, Any]:
        """The request's per-frame overrides, parsed by the detector's configuration.

        Raises:
            CodecError: ``bad_request`` for an unknown or build option or a bad value.
        """
        given = {  # not Zenoh's own, nor the describe flag
            k: v for k, v in params.items() if not k.startswith("_") and k != DESCRIBE_PARAMETER
        }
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

    # Detect -------------------------------------------------------------------------

    def _take_batch(self) -> list[Job] | None:
        """The oldest ready job and every other ready one with its overrides, up to
        ``batch_max`` (None: nothing more will come). Waits only while nothing is ready."""
        with self._lock:
            while not self._ready:
                if self._prepared_all:
                    return None
                self._ready_cv.wait()
            batch = [self._ready.popleft()]
            key = batch[0].batch_key()
            others: list[Job] = []
            while self._ready and len(batch) < self.batch_max:
                job = self._ready.popleft()
                (batch if job.batch_key() == key else others).append(job)
            self._ready.extendleft(reversed(others))
            self._ready_streams -= sum(job.kind == "stream" for job in batch)
            self._intake.notify()  # room in the ready list again
        return batch

    def _detect_loop(self) -> None:
        while (batch := self._take_batch()) is not None:
            if len(batch) == 1 or not self._detect_batch(batch):
                for job in batch:
                    self._detect_one(job)
        self._to_finish.put(_STOP)

    def _detect_batch(self, batch: list[Job]) -> bool:
        """One ``detect_batch`` call for ``batch``; False if it raised (then each frame is
        detected alone, so that only a bad one fails and with its own error)."""
        detect_batch = getattr(self.detector, "detect_batch", None)
        if detect_batch is None:
            return False
        start = time.perf_counter()
        try:
            results = detect_batch([_image(job) for job in batch], **batch[0].overrides)
            if len(results) != len(batch):
                raise RuntimeError(f"{len(results)} results for {len(batch)} frames")
        except Exception as exc:
            log.debug("camera %s: a batch of %d failed (%s)", self.camera, len(batch), exc)
            return False
        elapsed = time.perf_counter() - start
        self._count("batches")
        self._count("batched_frames", len(batch))
        for job, kps in zip(batch, results):
            job.kps = kps
            job.timing["detect_s"] = elapsed
            self._to_finish.put(job)
        return True

    def _detect_one(self, job: Job) -> None:
        start = time.perf_counter()
        try:
            job.kps = self.detector.detect(_image(job), **job.overrides)
        except ParameterError as exc:
            self._fail(job, ErrorCode.BAD_REQUEST, str(exc))
            return
        except ImageShapeError as exc:
            self._fail(job, ErrorCode.BAD_FRAME, str(exc))
            return
        except Exception as exc:  # a detector fault must not kill the camera's worker
            log.exception("camera %s: detect failed", self.camera)
            self._fail(job, ErrorCode.INTERNAL, f"detect failed: {type(exc).__name__}: {exc}")
            return
        job.timing["detect_s"] = time.perf_counter() - start
        self._to_finish.put(job)

    # Finish -------------------------------------------------------------------------

    def _finish_loop(self) -> None:
        while (job := self._to_finish.get()) is not _STOP:
            try:
                settings = self._settings_for(job.overrides)
                job.timing["total_s"] = time.perf_counter() - job.received
                frame = job.frame
                kps = job.kps
                if job.describe:
                    if not isinstance(self.detector, SphereFast):
                        self._fail(job, ErrorCode.BAD_REQUEST, "this detector cannot describe")
                        continue
                    kps = describe_keypoints(self.detector, frame.image, kps)
                msg = keypoints_message(
                    kps,
                    frame_id=frame.frame_id,
                    sequence=frame.sequence,
                    stamp_ns=frame.stamp_ns,
                    settings=settings,
                    timing=job.timing,
                )
                # Counted before it leaves: whoever receives a result finds it counted.
                self._count("processed")
                try:
                    self.sink.deliver(self.camera, job, msg)
                except Exception:
                    self._count("processed", -1)
                    raise
                self._release(job)
            except Exception as exc:
                log.exception("camera %s: sending a result failed", self.camera)
                self._fail(job, ErrorCode.INTERNAL, f"sending the result failed: {exc}")

    def _fail(self, job: Job, code: ErrorCode, message: str) -> None:
        self._count(f"errors.{code.value}")
        self._report(job, code, message)
        self._release(job)

    def _report(self, job: Job, code: ErrorCode, message: str) -> None:
        try:
            self.sink.fail(self.camera, job, code, message)
        except Exception:
            log.exception("camera %s: reporting an error failed", self.camera)

    def _release(self, job: Job) -> None:
        if job.kind == "request":
            with self._lock:
                self._requests.release(job.client)

    # Shutdown -----------------------------------------------------------------------

    def close(self, timeout: float = 10.0) -> bool:
        """Refuse new work, finish everything queued, stop the threads.

        Returns:
            True if every thread stopped within ``timeout`` seconds.
        """
        with self._lock:
            self._closing = True
            self._intake.notify_all()
        deadline = time.monotonic() + timeout
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        return not any(t.is_alive() for t in self._threads)


def _image(job: Job) -> Any:
    """The decoded image of a job past the prepare stage."""
    assert job.frame is not None, "a job reaches detection only after decoding"
    return job.frame.image


def _describe_flag(params: dict[str, str]) -> bool:
    """The ``describe`` selector parameter as a bool (absent: False; bare ``describe``: True).

    Raises:
        CodecError: ``bad_request`` for a value that is not a boolean word.
    """
    value = params.get(DESCRIBE_PARAMETER)
    if value is None:
        return False
    word = str(value).strip().lower()
    if word in _TRUE:
        return True
    if word in _FALSE:
        return False
    raise CodecError(ErrorCode.BAD_REQUEST, f"describe must be true or false, got {value!r}")
