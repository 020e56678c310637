"""A Python client of the detection service.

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
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import zenoh

from .codec import (
    CodecError,
    KeypointsMessage,
    decode_error,
    decode_keypoints,
    encode_compressed_frame,
    encode_raw_frame,
)
from .keys import key, liveliness_key
from .zenoh_config import ZenohSettings

log = logging.getLogger("spherefast.client")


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
    ) -> None:
        endpoints = (connect,) if isinstance(connect, str) else tuple(connect or ())
        settings = ZenohSettings(
            mode=mode,
            connect=endpoints or None,
            config_file=zenoh_config,
            multicast_scouting=multicast_scouting,
        )
        self._session = zenoh.open(settings.to_zenoh())
        self.timeout = float(timeout)
        self._seq = itertools.count()
        self._seq_lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}

    def __enter__(self) -> DetectorClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the session (idempotent)."""
        if not self._session.is_closed():
            self._session.close()

    def _next_sequence(self) -> int:
        with self._seq_lock:
            return next(self._seq)

    def _payload(
        self,
        image: np.ndarray | bytes,
        fmt: str,
        sequence: int | None,
        stamp_ns: int | None,
        frame_id: str,
    ) -> tuple[bytes, int]:
        if isinstance(image, (bytes, bytearray)):
            return bytes(image), -1
        seq = self._next_sequence() if sequence is None else int(sequence)
        meta = {
            "frame_id": frame_id,
            "sequence": seq,
            "stamp_ns": time.time_ns() if stamp_ns is None else int(stamp_ns),
        }
        if fmt == "raw":
            return encode_raw_frame(image, **meta), seq
        return encode_compressed_frame(image, fmt, **meta), seq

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
        **options: Any,
    ) -> KeypointsMessage:
        """Detect corners in one frame by request/reply.

        Args:
            camera: the camera id.
            image: uint8 ``[H, W]`` / BGR ``[H, W, 3]`` array, or an encoded frame payload.
            timeout: seconds (default: the client's); retried while no service answers.
            threshold, n: per-request detector overrides.
            format: "raw", "png" or "jpeg" for array images.
            sequence, stamp_ns, frame_id: frame metadata (default: a counter, now, "").
            options: any other per-frame detector option (``nonmax=False``,
                ``max_keypoints=500``, ...: ``spherefast_warp.config.FRAME_KEYS``); the
                service validates them (an unknown or build option is ``BadRequestError``).

        Returns:
            The keypoints, with the frame's sequence and timestamp echoed.

        Raises:
            ServiceError: a subclass per error code (``BusyError``, ``BadFrameError``,
                ``UnknownCameraError``, ``SizeMismatchError``, ...).
            DetectTimeoutError: no answer within ``timeout``.
            CodecError: the image cannot be encoded, or the reply does not decode.
        """
        payload, _ = self._payload(image, format, sequence, stamp_ns, frame_id)
        given = {"threshold": threshold, "n": n, **options}
        params = {k: _parameter(v) for k, v in given.items() if v is not None}
        selector = zenoh.Selector(key(camera, "detect"), params)
        timeout = self.timeout if timeout is None else float(timeout)
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DetectTimeoutError(
                    f"no service answered {key(camera, 'detect')} within {timeout:g} s"
                )
            replies = list(self._session.get(selector, payload=payload, timeout=remaining))
            errors = []
            for reply in replies:
                if reply.ok is not None:
                    return decode_keypoints(reply.ok.payload.to_bytes())
                errors.append(reply.err.payload.to_bytes())
            if errors:
                err = error_from_reply(errors[0])
                if err.code not in ("shutting_down", "unknown"):
                    raise err
            # No queryable (service down or restarting): try again shortly.
            time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))

    def publish(
        self,
        camera: str,
        image: np.ndarray | bytes,
        *,
        format: str = "raw",
        sequence: int | None = None,
        stamp_ns: int | None = None,
        frame_id: str = "",
    ) -> int:
        """Publish a frame on ``spherefast/<camera>/image`` (the stream path).

        Returns:
            The frame's sequence number (-1 for a pre-encoded payload).
        """
        payload, seq = self._payload(image, format, sequence, stamp_ns, frame_id)
        pub = self._publishers.get(camera)
        if pub is None:
            pub = self._publishers[camera] = self._session.declare_publisher(key(camera, "image"))
        pub.put(payload)
        return seq

    def subscribe(self, camera: str, callback: Callable[[KeypointsMessage], None]) -> Subscription:
        """Call ``callback(keypoints)`` for every result on ``spherefast/<camera>/keypoints``.

        ``camera`` may be ``"*"`` for all cameras. The callback runs on a Zenoh thread:
        keep it short (hand work to a queue). Undecodable samples are logged and skipped.
        """

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                kps = decode_keypoints(sample.payload.to_bytes())
            except CodecError as exc:
                log.warning("skipping a bad keypoints sample on %s: %s", sample.key_expr, exc)
                return
            callback(kps)

        return Subscription(self._session.declare_subscriber(key(camera, "keypoints"), on_sample))

    def info(self, camera: str, *, timeout: float | None = None) -> dict[str, Any]:
        """The camera's model, image size, detector settings and counters.

        Raises:
            UnknownCameraError, DetectTimeoutError.
        """
        replies = list(self._session.get(key(camera, "info"), timeout=timeout or self.timeout))
        for reply in replies:
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        if replies:
            raise error_from_reply(replies[0].err.payload.to_bytes())
        raise DetectTimeoutError(f"no service answered {key(camera, 'info')}")

    def services(self, *, timeout: float = 1.0) -> list[str]:
        """Instance names of the services whose liveliness token is up."""
        replies = self._session.liveliness().get(liveliness_key("*"), timeout=timeout)
        return sorted(str(r.ok.key_expr).rsplit("/", 1)[1] for r in replies if r.ok is not None)

    def cameras(self, *, timeout: float = 1.0) -> dict[str, dict[str, Any]]:
        """Every camera served by a live service: ``{camera id: info}``."""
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
