"""A Python client of the detection service (the wire: docs/wire-format.md).

Frames go out as Foxglove protobuf images (``cdr=True``: ``sensor_msgs`` CDR), with their
Zenoh encoding and the attachment (sequence, source timestamp, request id); replies come
back as ``spherefast.v1.Keypoints`` (or CDR) and decode to a
:class:`~spherefast_service.codec.KeypointsMessage`; error replies raise one typed
:class:`ServiceError` subclass per code.

Example:
    >>> from spherefast_service.client import DetectorClient
    >>> with DetectorClient(connect="tcp/127.0.0.1:7447") as client:  # doctest: +SKIP
    ...     kps = client.detect("front", image, timeout=2.0)
    ...     print(len(kps), kps.xy[:3], kps.timing["detect_s"])
"""

from __future__ import annotations

import itertools
import json
import logging
import queue
import random
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from .codec import (
    CodecError,
    KeypointsMessage,
    WireAttachment,
    decode_error,
    decode_keypoints,
    encode_frame,
)
from .codec.wire import frame_schema
from .keys import (
    camera_id_problem,
    camera_liveliness_key,
    instance_key,
    key,
    liveliness_key,
    parse_camera_liveliness,
)
from .replicas import Dispatcher, DispatchTimeout, ReplicaSet, ReplicaUnavailable
from .zenoh_config import MIN_RX_MESSAGE_BYTES, ZenohSettings

log = logging.getLogger("spherefast.client")

_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}


class ServiceError(Exception):
    """An error reply from the service (or no reply at all).

    Attributes:
        code: the wire error code (``busy``, ``bad_frame``, ..., ``timeout``).
        message: the service's explanation.
    """

    code = "unknown"

    def __init__(self, message: str, code: str | None = None) -> None:
        super().__init__(f"{code or self.code}: {message}")
        self.code = code or self.code
        self.message = message


class DetectTimeoutError(ServiceError, TimeoutError):
    """No service answered in time (none is up, or it is overloaded)."""

    code = "timeout"


class ServiceUnreachableError(DetectTimeoutError):
    """No spherefast service is reachable on the client's endpoints: none has announced
    itself since the client opened (a wrong endpoint, or the service is not running).

    Raised after :attr:`DetectorClient.discovery_s` (1 s) instead of the whole timeout. A
    subclass of :class:`DetectTimeoutError`.
    """

    code = "unreachable"


class Backoff:
    """Jittered exponential back-off: the k-th delay is uniform in
    ``[0, min(cap, base * 2**k)]`` ("full jitter"), so clients refused at the same moment
    do not come back at the same moment.

    Example:
        >>> b = Backoff(base=0.01, cap=0.5, rng=random.Random(0))
        >>> [round(b.next(), 4) for _ in range(4)]
        [0.0084, 0.0152, 0.0168, 0.0207]
    """

    def __init__(
        self, base: float = 0.01, cap: float = 0.5, rng: random.Random | None = None
    ) -> None:
        self.base, self.cap = base, cap
        self.attempts = 0
        self._rng = rng or random.Random()

    def next(self) -> float:
        """The next delay, seconds."""
        ceiling = min(self.cap, self.base * 2 ** min(self.attempts, 60))
        self.attempts += 1
        return self._rng.uniform(0.0, ceiling)


def _error_class(code: str) -> type[ServiceError]:
    name = "".join(p.title() for p in code.split("_")) + "Error"
    return type(name, (ServiceError,), {"code": code, "__doc__": f"Error reply ``{code}``."})


BadFrameError = _error_class("bad_frame")
UnsupportedEncodingError = _error_class("unsupported_encoding")
TooLargeError = _error_class("too_large")
BadRequestError = _error_class("bad_request")
UnknownCameraError = _error_class("unknown_camera")
SizeMismatchError = _error_class("size_mismatch")
BusyError = _error_class("busy")
ShuttingDownError = _error_class("shutting_down")
InternalError = _error_class("internal")
_BY_CODE: dict[str, type[ServiceError]] = {
    c.code: c
    for c in (
        BadFrameError,
        UnsupportedEncodingError,
        TooLargeError,
        BadRequestError,
        UnknownCameraError,
        SizeMismatchError,
        BusyError,
        ShuttingDownError,
        InternalError,
    )
}


def error_from_reply(payload: bytes) -> ServiceError:
    """The typed exception for an error reply's payload."""
    code, message = decode_error(payload)
    return _BY_CODE.get(code, ServiceError)(message, code)


def _parameter(value: Any) -> str:
    """A selector parameter's text (the service parses it with ``DetectorConfig``)."""
    return ("true" if value else "false") if isinstance(value, bool) else str(value)


class Subscription:
    """A keypoints subscription; :meth:`close` (or ``with``) ends it."""

    def __init__(self, subscriber: Any) -> None:
        self._subscriber = subscriber

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._subscriber.undeclare()


class DetectorClient:
    """Talk to one or more detection services over Zenoh.

    Args:
        connect: endpoint(s) of a service or router, e.g. ``"tcp/127.0.0.1:7447"``.
        mode: Zenoh mode of the client's own session. "peer" (default) opens even while
            the service is down and reconnects when it comes back.
        zenoh_config: a Zenoh JSON5 file (TLS, credentials), passed through unchanged.
        multicast_scouting: None leaves Zenoh's default.
        timeout: default request timeout, seconds.
        discovery_s: how long a request waits for a first service to announce itself
            before saying that none is reachable (:class:`ServiceUnreachableError`).

    A request refused with ``busy`` (or ``shutting_down``) is retried after a jittered,
    exponentially growing pause until its timeout, not at once into the overload; one that
    finds no service is retried the same way while a service has been seen (it may be
    restarting), and fails at once with :class:`ServiceUnreachableError` if none has.

    Replicas: the client follows which instances serve each camera (their liveliness
    tokens) and sends each ``detect`` to one of them by its instance key, least in flight
    first, round-robin among equals (two replicas get half each); a replica that dies,
    refuses (``busy``) or does not answer within its share of the timeout hands the
    request to another, within the caller's timeout, and the caller gets exactly one
    answer (:mod:`spherefast_service.replicas`, docs/deployment.md#replicas).

    Raises:
        ConfigError: the Zenoh configuration is rejected.
        zenoh.ZError: the session cannot be opened.
    """

    def __init__(
        self,
        connect: str | Iterable[str] | None = "tcp/127.0.0.1:7447",
        *,
        mode: str = "peer",
        zenoh_config: str | None = None,
        multicast_scouting: bool | None = False,
        timeout: float = 5.0,
        discovery_s: float = 1.0,
    ) -> None:
        endpoints = (connect,) if isinstance(connect, str) else tuple(connect or ())
        self.endpoints = endpoints
        settings = ZenohSettings(
            mode=mode,
            connect=endpoints or None,
            config_file=None if zenoh_config is None else Path(zenoh_config),
            multicast_scouting=multicast_scouting,
        )
        # Retry a lost or refused connection every half second (Zenoh's default backs off
        # to 4 s): a client started before its service finds it as soon as it is up.
        self._session = zenoh.open(settings.to_zenoh(defaults={"connect/retry": _RETRY}))
        self.timeout = float(timeout)
        self.discovery_s = float(discovery_s)
        self._seq = itertools.count()
        self._seq_lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._limits: dict[str, int | None] = {}
        # Instances whose liveliness token is up, kept by a liveliness subscriber.
        self._alive: set[str] = set()
        self._seen_service = threading.Event()
        self._alive_lock = threading.Lock()
        self._liveliness = self._session.liveliness().declare_subscriber(
            liveliness_key("*"), self._on_token, history=True
        )
        # Every request names this session as its client (source info: the service's
        # unit of fair share, docs/wire-format.md#clients); a querier gives the entity id.
        self._identity = self._session.declare_querier(key("*", "detect"))
        self._requests = itertools.count()
        # The live replicas of every camera (per-camera tokens): a detect goes to one of
        # them by instance key and fails over to another (docs/deployment.md#replicas).
        self._replicas = ReplicaSet()
        self._dispatcher: Dispatcher[zenoh.Sample] = Dispatcher(
            self._replicas, backoff=lambda: Backoff().next
        )
        self._camera_tokens = self._session.liveliness().declare_subscriber(
            camera_liveliness_key("*", "*"), self._on_camera_token, history=True
        )
        self._request_ids = itertools.count(1)

    def __enter__(self) -> DetectorClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the session (idempotent)."""
        if not self._session.is_closed():
            self._session.close()

    def _on_token(self, sample: zenoh.Sample) -> None:
        instance = str(sample.key_expr).rsplit("/", 1)[1]
        with self._alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(instance)
                self._seen_service.set()
            else:
                self._alive.discard(instance)

    def _on_camera_token(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        self._replicas.on_liveliness(parse_camera_liveliness(str(sample.key_expr)), alive)

    def replicas(self, camera: str) -> tuple[str, ...]:
        """The instances serving ``camera`` now (their liveliness tokens are up), sorted."""
        return self._replicas.live(camera)

    def _ask_replica(self, camera: str, params: dict[str, str], **get: Any) -> Any:
        """The attempt function of :meth:`Dispatcher.call` for a detect of ``camera``:
        one query to one replica's instance key, its outcome as the dispatcher wants it."""

        def attempt(instance: str, deadline: float, gone: threading.Event) -> zenoh.Sample:
            replies: queue.Queue[Any] = queue.Queue()
            with self._seq_lock:
                source = zenoh.SourceInfo(self._identity.id, next(self._requests))
            self._session.get(
                zenoh.Selector(instance_key(camera, "detect", instance), params),
                zenoh.handlers.Callback(replies.put, lambda: replies.put(None)),
                timeout=max(0.001, deadline - time.monotonic()),
                source_info=source,
                **get,
            )
            while True:  # the reply, the query's end, or the replica's token going
                left = deadline - time.monotonic()
                try:
                    reply = replies.get(timeout=min(max(left, 0.0), 0.02))
                except queue.Empty:
                    if gone.is_set():
                        raise ReplicaUnavailable(instance, "gone") from None
                    if left <= 0:
                        raise ReplicaUnavailable(instance, "timeout") from None
                    continue
                if reply is None:  # ended without a reply: it died, or the time is up
                    why = "gone" if gone.is_set() else "timeout" if left <= 0.01 else "no_reply"
                    raise ReplicaUnavailable(instance, why)
                if reply.ok is not None:
                    return reply.ok
                error = error_from_reply(reply.err.payload.to_bytes())
                if error.code in ("busy", "shutting_down"):
                    raise ReplicaUnavailable(instance, error.code, error.message)
                if error.code == "unknown":  # Zenoh's own "Timeout"
                    raise ReplicaUnavailable(instance, "timeout", error.message)
                raise error

        return attempt

    def _where(self) -> str:
        return ", ".join(self.endpoints) or "the Zenoh network (no endpoint given)"

    def _require_service(self, deadline: float) -> None:
        """Return if a service has announced itself since the client opened (it may be
        restarting now); else wait for one up to :attr:`discovery_s` (not past
        ``deadline``).

        Raises:
            ServiceUnreachableError: none did.
        """
        wait = max(0.0, min(self.discovery_s, deadline - time.monotonic()))
        if self._seen_service.is_set() or self._seen_service.wait(wait):
            return
        # A policy may allow the liveliness query but not the subscriber: ask once.
        replies = self._session.liveliness().get(liveliness_key("*"), timeout=1.0)
        if any(r.ok is not None for r in replies):
            self._seen_service.set()
            return
        nodes = len(self._session.info.peers_zid()) + len(self._session.info.routers_zid())
        where = (
            f"connected to {nodes} Zenoh node(s), none of them a spherefast service"
            if nodes
            else "nothing answers there"
        )
        raise ServiceUnreachableError(
            f"no spherefast service is reachable on {self._where()}: {where} (no liveliness "
            f"token {liveliness_key('*')} within {wait:g} s)"
        )

    def _query(self, selector: Any, what: str, timeout: float, **get: Any) -> zenoh.Sample:
        """The first ok reply (a sample) for ``selector``; error replies raise their
        typed error, ``busy`` / ``shutting_down`` and no reply are retried with
        :class:`Backoff` until ``timeout`` (see the class docstring).

        Raises:
            ServiceError subclasses, DetectTimeoutError, ServiceUnreachableError.
        """
        deadline = time.monotonic() + timeout
        backoff = Backoff()
        last: ServiceError | None = None
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                if isinstance(last, BusyError):
                    raise BusyError(
                        f"{last.message} (still busy after {backoff.attempts + 1} "
                        f"tries over {timeout:g} s)"
                    )
                said = f"; the last reply was {last}" if last is not None else ""
                raise DetectTimeoutError(f"no service answered {what} within {timeout:g} s{said}")
            with self._seq_lock:
                source = zenoh.SourceInfo(self._identity.id, next(self._requests))
            replies = list(
                self._session.get(selector, timeout=remaining, source_info=source, **get)
            )
            for reply in replies:
                if reply.ok is not None:
                    return reply.ok
            errors = [error_from_reply(r.err.payload.to_bytes()) for r in replies]
            if errors:
                last = errors[0]
                if last.code not in ("busy", "shutting_down", "unknown"):
                    raise last
                if last.code == "unknown":  # Zenoh's own "Timeout": the loop ends it
                    last = None
            else:  # no queryable at all: no service, or one restarting
                self._require_service(deadline)
            time.sleep(min(backoff.next(), max(0.0, deadline - time.monotonic())))

    def _check_camera(self, camera: str) -> None:
        problem = camera_id_problem(camera)
        if problem is not None:
            raise BadRequestError(f"camera name {camera!r} {problem}")

    def _check_size(self, camera: str, payload: bytes, timeout: float) -> None:
        """Refuse a payload the camera cannot take before sending it: past the service's
        link limit Zenoh would drop it unanswered. Only payloads over the smallest link
        limit cost a look-up (of ``info``, once per camera)."""
        if len(payload) <= MIN_RX_MESSAGE_BYTES:
            return
        if camera not in self._limits:
            try:
                limits = self.info(camera, timeout=timeout).get("limits", {})
                self._limits[camera] = limits.get("max_frame_bytes")
            except ServiceError:
                return  # the request itself says what is wrong
        limit = self._limits[camera]
        if limit is not None and len(payload) > limit:
            raise TooLargeError(
                f"frame payload is {len(payload)} bytes, more than the {limit} "
                f"camera {camera!r} accepts (not sent)"
            )

    def _next_sequence(self) -> int:
        with self._seq_lock:
            return next(self._seq)

    def _payload(
        self,
        image: np.ndarray | bytes,
        fmt: str,
        cdr: bool,
        encoding: str | None,
        stamp_ns: int | None,
        frame_id: str,
    ) -> tuple[bytes, str]:
        """``(payload, Zenoh encoding)`` of an image, or of a pre-encoded message.

        Raises:
            CodecError: ``unsupported_encoding`` for bytes without a frame encoding, or an
                image that cannot be encoded.
        """
        if isinstance(image, (bytes, bytearray)):
            frame_schema(encoding or "")  # raises, naming the encodings a frame may have
            return bytes(image), str(encoding)
        stamp = time.time_ns() if stamp_ns is None else int(stamp_ns)
        return encode_frame(image, fmt, cdr=cdr, frame_id=frame_id, stamp_ns=stamp)

    def _attachment(self, sequence: int | None, request_id: int = 0) -> tuple[bytes, int]:
        """The attachment of a frame (:class:`~spherefast_service.codec.WireAttachment`)
        and its sequence number (the client's counter unless given)."""
        seq = self._next_sequence() if sequence is None else int(sequence)
        return WireAttachment(seq, time.time_ns(), request_id).encode(), seq

    def detect(
        self,
        camera: str,
        image: np.ndarray | bytes,
        *,
        timeout: float | None = None,
        threshold: int | None = None,
        n: int | None = None,
        format: str = "raw",
        sequence: int | None = None,
        stamp_ns: int | None = None,
        frame_id: str = "",
        cdr: bool = False,
        encoding: str | None = None,
        instance: str | None = None,
        **options: Any,
    ) -> KeypointsMessage:
        """Detect corners in one frame by request/reply.

        Args:
            camera: the camera id.
            image: uint8 ``[H, W]`` / BGR ``[H, W, 3]`` array, or a serialised image
                message (then ``encoding`` names it).
            timeout: seconds (default: the client's); retried while no service answers.
            threshold, n: per-request detector overrides.
            format: "raw", "png" or "jpeg" for array images.
            sequence, stamp_ns, frame_id: frame metadata (default: a counter, now, "").
            cdr: send a ``sensor_msgs`` CDR image (the reply is then CDR too) rather than
                a Foxglove protobuf one.
            encoding: the Zenoh encoding of a pre-encoded ``image`` (one of
                ``codec.FRAME_ENCODINGS``).
            instance: ask this instance (replica) only
                (``spherefast/v1/<camera>/instance/<instance>/detect``); default: one
                live replica chosen by the client, another if it fails (see the class
                docstring), or the camera's key while no replica has announced itself.
            options: any other per-frame detector option (``nonmax=False``,
                ``max_keypoints=500``, ...: ``spherefast_warp.config.FRAME_KEYS``); the
                service validates them (an unknown or build option is ``BadRequestError``).

        Returns:
            The keypoints, with the frame's sequence and timestamp echoed.

        Raises:
            ServiceError: a subclass per error code (``BadFrameError``,
                ``UnknownCameraError``, ``SizeMismatchError``, ...); ``BusyError`` once
                the timeout is spent on retries; ``BadRequestError`` at once for a camera
                name that is not an id (``"rig/left"``); ``TooLargeError`` at once for a
                payload larger than the camera accepts.
            DetectTimeoutError: no answer within ``timeout``.
            ServiceUnreachableError: no service is reachable at all (quickly).
            CodecError: the image cannot be encoded, or the reply does not decode.
        """
        self._check_camera(camera)
        payload, enc = self._payload(image, format, cdr, encoding, stamp_ns, frame_id)
        given = {"threshold": threshold, "n": n, **options}
        params = {k: _parameter(v) for k, v in given.items() if v is not None}
        where = (
            key(camera, "detect") if instance is None else instance_key(camera, "detect", instance)
        )
        selector = zenoh.Selector(where, params)
        timeout = self.timeout if timeout is None else float(timeout)
        self._check_size(camera, payload, timeout)
        with self._seq_lock:
            request_id = next(self._request_ids)
        attachment, _ = self._attachment(sequence, request_id)
        get = {"payload": payload, "encoding": enc, "attachment": attachment}
        if instance is None and self._replicas.live(camera):
            attempt = self._ask_replica(camera, params, **get)
            try:
                sample = self._dispatcher.call(camera, attempt, timeout=timeout)
            except DispatchTimeout as exc:
                if exc.last_reason == "busy":
                    raise BusyError(f"{exc} (still busy after {len(exc.attempts)} tries)") from exc
                raise DetectTimeoutError(str(exc)) from exc
        else:  # no replica announced (yet): the camera's key, Zenoh picks the queryable
            sample = self._query(selector, where, timeout, **get)
        return decode_keypoints(sample.payload.to_bytes(), str(sample.encoding))

    def publish(
        self,
        camera: str,
        image: np.ndarray | bytes,
        *,
        format: str = "raw",
        sequence: int | None = None,
        stamp_ns: int | None = None,
        frame_id: str = "",
        cdr: bool = False,
        encoding: str | None = None,
    ) -> int:
        """Publish a frame on ``spherefast/v1/<camera>/image`` (the stream path).

        Arguments as :meth:`detect`'s.

        Returns:
            The frame's sequence number (echoed in its keypoints).

        Raises:
            BadRequestError: ``camera`` is not a camera id.
            CodecError: the image cannot be encoded (or ``encoding`` is not a frame's).
        """
        self._check_camera(camera)
        payload, enc = self._payload(image, format, cdr, encoding, stamp_ns, frame_id)
        attachment, seq = self._attachment(sequence)
        pub = self._publishers.get(camera)
        if pub is None:
            pub = self._publishers[camera] = self._session.declare_publisher(key(camera, "image"))
        pub.put(payload, encoding=enc, attachment=attachment)
        return seq

    def subscribe(self, camera: str, callback: Callable[[KeypointsMessage], None]) -> Subscription:
        """Call ``callback(keypoints)`` for every result on ``spherefast/v1/<camera>/keypoints``.

        ``camera`` may be ``"*"`` for all cameras. The callback runs on a Zenoh thread:
        keep it short (hand work to a queue). Undecodable samples are logged and skipped.
        """

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                kps = decode_keypoints(sample.payload.to_bytes(), str(sample.encoding))
            except CodecError as exc:
                log.warning("skipping a bad keypoints sample on %s: %s", sample.key_expr, exc)
                return
            callback(kps)

        return Subscription(self._session.declare_subscriber(key(camera, "keypoints"), on_sample))

    def info(
        self, camera: str, *, timeout: float | None = None, instance: str | None = None
    ) -> dict[str, Any]:
        """The camera's model, image size, detector settings (and their
        ``settings_digest``), limits and counters, from one instance serving it (``instance``
        names which; default: Zenoh's pick).

        Raises:
            UnknownCameraError, BadRequestError, DetectTimeoutError,
            ServiceUnreachableError.
        """
        self._check_camera(camera)
        timeout = self.timeout if timeout is None else float(timeout)
        where = key(camera, "info") if instance is None else instance_key(camera, "info", instance)
        return json.loads(self._query(where, where, timeout).payload.to_bytes())

    def services(self, *, timeout: float = 1.0) -> list[str]:
        """Instance names of the services whose liveliness token is up (waiting up to the
        discovery window after opening for the first to show)."""
        self._seen_service.wait(min(self.discovery_s, timeout))
        replies = self._session.liveliness().get(liveliness_key("*"), timeout=timeout)
        found = {str(r.ok.key_expr).rsplit("/", 1)[1] for r in replies if r.ok is not None}
        # A liveliness get just after the subscriber's declaration may come back empty
        # (seen with client-mode sessions): the subscriber's view covers that moment.
        with self._alive_lock:
            return sorted(found | self._alive)

    def cameras(self, *, timeout: float = 1.0) -> dict[str, dict[str, Any]]:
        """Every camera served by a live service: ``{camera id: info}`` (one entry per
        camera; replicas of a camera give the same settings).

        Raises:
            ServiceUnreachableError: no service is reachable (rather than ``{}``).
        """
        self._require_service(time.monotonic() + timeout)
        alive = set(self.services(timeout=timeout))
        replies = self._session.get(
            key("*", "info"),
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
        out: dict[str, dict[str, Any]] = {}
        for reply in replies:
            if reply.ok is None:
                continue
            info = json.loads(reply.ok.payload.to_bytes())
            if info.get("instance") in alive:
                out[info["camera"]] = info
        return dict(sorted(out.items()))
