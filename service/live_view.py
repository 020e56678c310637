"""A live view in the Foxglove app: the frames, keypoints and overlay over Foxglove's WebSocket.

:class:`LiveView` runs the WebSocket server of the official Foxglove SDK (``foxglove-sdk``,
``foxglove.start_server``) and is fed like the recorder (:meth:`LiveView.write` takes what
:meth:`~spherefast_service.recorder.KeypointRecorder.write` takes). Per image topic
``<topic>`` it advertises three channels, named as in a Foxglove-profile recording so that
one Foxglove layout serves both:

* ``<topic>``: the frame as it arrived, ``foxglove.RawImage`` or ``foxglove.CompressedImage``
  (the received protobuf bytes: a JPEG is not decoded or re-encoded);
* ``<topic>/keypoints``: ``spherefast.v1.Keypoints`` (schema: the committed ``.proto``'s
  ``FileDescriptorSet``);
* ``<topic>/annotations``: ``foxglove.ImageAnnotations``, one ``POINTS`` annotation at the
  corners (+0.5 px: Foxglove counts from a pixel's corner), stamped with the image's time
  (how the Image panel pairs them).

All three are protobuf channels encoded by the codecs the recorder uses
(:mod:`spherefast_service.codec.messages`). Channels are advertised when their topic's first
frame arrives; nothing is encoded for a topic nobody watches.

Never blocking the detector: :meth:`LiveView.write` only appends to a bounded queue
(``queue_size`` frames) served by a worker thread that encodes and hands messages to the
SDK; when the worker falls behind, the oldest queued frame is dropped and counted
(:attr:`LiveView.stats`). The SDK keeps a bounded backlog per client
(``message_backlog_size`` messages) and drops that client's oldest message when it cannot
keep up, so one slow viewer stalls neither the worker nor the other viewers.

References:
    Foxglove WebSocket protocol v1 (github.com/foxglove/ws-protocol, docs/spec.md);
    Foxglove SDK, "WebSocket server" (docs.foxglove.dev/docs/sdk/websocket-server);
    deep links (docs.foxglove.dev/docs/visualization/shareable-links).
"""

from __future__ import annotations

import logging
import queue
import socket
import threading
import time
import weakref
from dataclasses import dataclass
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .codec import KeypointsMessage

__all__ = [
    "FOXGLOVE_HOST",
    "FOXGLOVE_PORT",
    "LiveView",
    "LiveViewError",
    "LiveViewStats",
    "add_foxglove_arguments",
]

log = logging.getLogger("spherefast.service")

#: The live view's defaults (serve's ``foxglove_port`` / ``foxglove_host``, the flags):
#: the Foxglove app's default port, this machine only.
FOXGLOVE_PORT = 8765
FOXGLOVE_HOST = "127.0.0.1"
#: Frames waiting for the worker; each holds its image, so this bounds memory too.
DEFAULT_QUEUE_SIZE = 8
#: Messages the SDK buffers per client (three per frame): about ten frames.
DEFAULT_CLIENT_BACKLOG = 30
_STOP = object()
_DROP_LOG_S = 10.0


class LiveViewError(RuntimeError):
    """The live view could not start (port in use, bad host, SDK missing) or was closed."""


@dataclass(frozen=True)
class LiveViewStats:
    """Frames through a :class:`LiveView` so far.

    Attributes:
        received: frames given to :meth:`LiveView.write`.
        shown: frames sent to at least one subscribed viewer.
        unwatched: frames nobody subscribed to (nothing encoded).
        dropped: frames dropped, oldest first, because the queue was full.
        failed: frames whose encoding or hand-over raised (logged).
        subscriptions: viewers' channel subscriptions now (a viewer showing one camera's
            image, keypoints and annotations holds three).
    """

    received: int = 0
    shown: int = 0
    unwatched: int = 0
    dropped: int = 0
    failed: int = 0
    subscriptions: int = 0


def add_foxglove_arguments(p: Any) -> None:
    """``--foxglove [PORT]`` and ``--foxglove-host`` (``serve`` and ``replay``; None when
    not given)."""
    p.add_argument(
        "--foxglove",
        nargs="?",
        const=FOXGLOVE_PORT,
        type=int,
        metavar="PORT",
        help=f"stream frames, keypoints and annotations to the Foxglove app over its "
        f"WebSocket protocol on PORT [default {FOXGLOVE_PORT}; 0: any free port]",
    )
    p.add_argument(
        "--foxglove-host",
        metavar="HOST",
        help=f"address the live view binds [default {FOXGLOVE_HOST}: this machine only; "
        "0.0.0.0: every interface, no authentication]",
    )


def _imports() -> SimpleNamespace:
    """What a live view needs, imported when one starts (so that the flags and the
    defaults above cost nothing to import, and a missing SDK is a :class:`LiveViewError`).

    The codecs are the recorder's; the recorder owns "a frame as its Foxglove message" and
    "keypoints from a message or its bytes", and mcap's protobuf support builds a message's
    ``FileDescriptorSet`` the way MCAP readers expect: the live view shows exactly what a
    recording holds.
    """
    try:
        import foxglove
        from mcap_protobuf.schema import build_file_descriptor_set

        from .recorder import frame_message, keypoints_value
    except ImportError as exc:
        raise LiveViewError(
            f"the live view needs foxglove-sdk and mcap's protobuf support "
            f"(pip install 'spherefast[service,mcap]'): {exc}"
        ) from exc
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    from .codec import COMPRESSED_SCHEMA
    from .codec.messages import annotations_proto, encode_keypoints_proto
    from .msgs.keypoints_pb2 import Keypoints

    return SimpleNamespace(
        foxglove=foxglove,
        build_file_descriptor_set=build_file_descriptor_set,
        frame_message=frame_message,
        keypoints_value=keypoints_value,
        annotations_proto=annotations_proto,
        encode_keypoints_proto=encode_keypoints_proto,
        # kind -> protobuf class; any other image schema is a RawImage
        proto_classes={
            "keypoints": Keypoints,
            "annotations": ImageAnnotations,
            COMPRESSED_SCHEMA: CompressedImage,
        },
        raw_image=RawImage,
    )


def _display_host(host: str) -> str:
    """The host a viewer should dial: the machine's name when bound to every interface."""
    return socket.gethostname() if host in ("0.0.0.0", "::", "") else host


class _Subscriptions:
    """The SDK's server listener: counts subscriptions (called on the SDK's threads)."""

    def __init__(self, view: LiveView) -> None:
        self._view = weakref.ref(view)

    def on_subscribe(self, client: Any, channel: Any) -> None:
        if (view := self._view()) is not None:
            view._subscribed(1, client.id, channel.topic)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        if (view := self._view()) is not None:
            view._subscribed(-1, client.id, channel.topic)


class LiveView:
    """Stream frames, keypoints and annotations to the Foxglove app (see the module docstring).

    Args:
        port: TCP port of the WebSocket server (default 8765, the Foxglove app's); 0
            picks a free one (read :attr:`port`).
        host: address to bind (``"0.0.0.0"``: every interface, for a viewer on another
            machine; the default, ``127.0.0.1``, only accepts viewers on this one).
        queue_size: frames held for the worker before the oldest is dropped.
        message_backlog_size: messages the SDK buffers per client before dropping that
            client's oldest.
        name: the server name the Foxglove app shows.

    Raises:
        LiveViewError: the port is in use, the host does not resolve, or foxglove-sdk is
            not installed.
        ValueError: a queue or backlog size below 1, a port outside 0..65535.

    Example:
        >>> with LiveView(0) as live:  # doctest: +SKIP
        ...     print(live.open_url)
        ...     live.write("front", frame, keypoints_message(kps, ...), kps, time.time_ns())
    """

    def __init__(
        self,
        port: int = FOXGLOVE_PORT,
        *,
        host: str = FOXGLOVE_HOST,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        message_backlog_size: int = DEFAULT_CLIENT_BACKLOG,
        name: str = "spherefast",
    ) -> None:
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"port is {port}, expected 0..65535 (0 picks a free one)")
        if queue_size < 1 or message_backlog_size < 1:
            raise ValueError(
                f"queue_size is {queue_size} and message_backlog_size is "
                f"{message_backlog_size}; both must be at least 1"
            )
        self._lib = _imports()
        fox = self._lib.foxglove
        self._context = fox.Context()  # our channels only: not the SDK's global context
        try:
            self._server = fox.start_server(
                name=name,
                host=host,
                port=int(port),
                context=self._context,
                message_backlog_size=message_backlog_size,
                server_listener=_Subscriptions(self),
            )
        except RuntimeError as exc:  # the SDK raises RuntimeError("FoxgloveError: ...")
            why = str(exc).removeprefix("FoxgloveError: ")
            hint = " (another live view or program holds it; pick another or 0)"
            in_use = "in use" in why
            raise LiveViewError(
                f"cannot start the Foxglove live view on {host}:{port}: {why}"
                + (hint if in_use else "")
            ) from exc
        self.host = host
        self.port: int = self._server.port
        self._schemas: dict[str, Any] = {}
        self._channels: dict[tuple[str, str], Any] = {}
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._put_lock = threading.Lock()
        self._done = threading.Condition()
        self._counts = dict.fromkeys(
            ("received", "shown", "unwatched", "dropped", "failed", "subscriptions"), 0
        )
        self._closed = False
        self._last_drop_log = -float("inf")
        self._worker = threading.Thread(target=self._run, name="sf-live-view", daemon=True)
        self._worker.start()
        log.info("Foxglove live view on %s: open %s or %s", self.url, self.open_url, self.app_url)

    # Addresses ----------------------------------------------------------------------

    @property
    def url(self) -> str:
        """The WebSocket address, ``ws://host:port``."""
        return f"ws://{_display_host(self.host)}:{self.port}"

    @property
    def open_url(self) -> str:
        """A deep link that opens the Foxglove desktop app on this live view."""
        return f"foxglove://open?ds=foxglove-websocket&ds.url={self.url}"

    @property
    def app_url(self) -> str:
        """The same in the Foxglove web app (the SDK's link)."""
        return f"https://app.foxglove.dev/~/view?ds=foxglove-websocket&ds.url={self.url}"

    # Feeding --------------------------------------------------------------------------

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
        """Queue one frame's detections for the viewers; never waits.

        Arguments as :meth:`spherefast_service.recorder.KeypointRecorder.write` (the
        publish time and sequence are accepted for that symmetry; the WebSocket protocol
        carries one timestamp, ``log_time_ns``). When the queue is full the oldest queued
        frame is dropped (:attr:`stats`).

        Raises:
            LiveViewError: after :meth:`close`.
        """
        if self._closed:
            raise LiveViewError(f"the live view on {self.url} is closed")
        with self._done:  # counted first, so that flush() never settles early
            self._counts["received"] += 1
        self._put((topic, frame, keypoints, kps, int(log_time_ns)))

    def _put(self, item: Any) -> None:
        with self._put_lock:
            while True:
                try:
                    self._queue.put_nowait(item)
                    return
                except queue.Full:
                    try:
                        old = self._queue.get_nowait()
                    except queue.Empty:
                        continue
                    if old is not _STOP:
                        self._count("dropped")
                        self._report_drops()

    def _report_drops(self) -> None:
        """A warning when frames are dropped, at most every ``_DROP_LOG_S`` seconds."""
        now = time.monotonic()
        if now - self._last_drop_log >= _DROP_LOG_S:
            self._last_drop_log = now
            log.warning(
                "Foxglove live view: %d frame(s) dropped so far; it sends slower than "
                "frames come (queue of %d frames); detection is not affected",
                self.stats.dropped,
                self._queue.maxsize,
            )

    def _count(self, name: str) -> None:
        with self._done:
            self._counts[name] += 1
            self._done.notify_all()

    @property
    def stats(self) -> LiveViewStats:
        """Counters so far (a snapshot)."""
        with self._done:
            return LiveViewStats(**self._counts)

    def wait_for_subscriptions(self, n: int, timeout: float | None = None) -> bool:
        """Wait until viewers hold at least ``n`` subscriptions (a script that must not
        start before its viewer, a test). Returns False if ``timeout`` passed first."""
        with self._done:
            return self._done.wait_for(lambda: self._counts["subscriptions"] >= n, timeout)

    def _subscribed(self, change: int, client_id: int, topic: str) -> None:
        with self._done:
            self._counts["subscriptions"] += change
            self._done.notify_all()
        log.debug("live view: viewer %d %s %s", client_id, "+" if change > 0 else "-", topic)

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every frame written so far is shown, unwatched, dropped or failed.

        Returns:
            False if ``timeout`` seconds passed first.
        """

        def settled() -> bool:
            c = self._counts
            return c["shown"] + c["unwatched"] + c["dropped"] + c["failed"] >= c["received"]

        with self._done:
            return self._done.wait_for(settled, timeout)

    # The worker -----------------------------------------------------------------------

    def _run(self) -> None:
        while (item := self._queue.get()) is not _STOP:
            try:
                outcome = "shown" if self._show(*item) else "unwatched"
            except Exception:
                log.exception("live view: topic %s: a frame could not be sent", item[0])
                outcome = "failed"
            self._count(outcome)

    def _channel(self, topic: str, kind: str) -> Any:
        """The channel of ``kind`` (``"keypoints"``, ``"annotations"`` or an image schema
        name) for ``topic``, advertised on first use; a topic whose frames change schema
        gets its image channel re-advertised (one channel per topic name)."""
        key = (topic, "image" if kind.startswith("foxglove.") else kind)
        chan = self._channels.get(key)
        if chan is not None and (key[1] != "image" or chan.schema_name() == kind):
            return chan
        if chan is not None:
            chan.close()
        fox = self._lib.foxglove
        if kind not in self._schemas:  # a protobuf schema: full name, FileDescriptorSet
            cls = self._lib.proto_classes.get(kind, self._lib.raw_image)
            data = self._lib.build_file_descriptor_set(cls).SerializeToString()
            self._schemas[kind] = fox.Schema(
                name=cls.DESCRIPTOR.full_name, encoding="protobuf", data=data
            )
        name = {"keypoints": f"{topic}/keypoints", "annotations": f"{topic}/annotations"}
        chan = fox.Channel(
            name.get(kind, topic),
            schema=self._schemas[kind],
            message_encoding="protobuf",
            context=self._context,
        )
        self._channels[key] = chan
        return chan

    def _show(
        self, topic: str, frame: Any, keypoints: KeypointsMessage | bytes, kps: Any, t: int
    ) -> bool:
        """Encode and send what the viewers of ``topic`` subscribed to; False if none."""
        image_schema, image = self._lib.frame_message(frame)
        chans = [self._channel(topic, k) for k in (image_schema, "keypoints", "annotations")]
        watched = [c.has_sinks() for c in chans]
        if not any(watched):
            return False
        if watched[0]:
            chans[0].log(image, log_time=t)
        if watched[1] or watched[2]:
            msg = self._lib.keypoints_value(keypoints)
            if watched[1]:
                chans[1].log(self._lib.encode_keypoints_proto(msg), log_time=t)
            if watched[2]:
                xy = msg.xy if kps is None else kps.xy
                ann = self._lib.annotations_proto(xy, int(frame.stamp_ns)).SerializeToString()
                chans[2].log(ann, log_time=t)
        return True

    # Stopping -------------------------------------------------------------------------

    def close(self, timeout: float = 5.0) -> None:
        """Send what is queued (up to ``timeout`` seconds), unadvertise, stop the server.

        Idempotent. Logs the counters when anything was dropped or failed.
        """
        if self._closed:
            return
        self._closed = True
        self._put(_STOP)
        self._worker.join(timeout)
        for chan in self._channels.values():
            chan.close()
        self._server.stop()
        s = self.stats
        level = logging.WARNING if s.dropped or s.failed else logging.INFO
        log.log(
            level,
            "Foxglove live view closed: %d frames, %d shown, %d unwatched, %d dropped "
            "(queue full), %d failed",
            s.received,
            s.shown,
            s.unwatched,
            s.dropped,
            s.failed,
        )

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
