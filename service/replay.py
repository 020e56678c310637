"""``spherefast-service replay``: publish a recording's frames to a running service.

Each image message becomes a frame (:mod:`spherefast_service.codec.frames`) on
``spherefast/v1/<camera>/image``, with its Zenoh encoding and the attachment (sequence,
source timestamp), at its original timing scaled by ``--rate`` (or as fast as
possible with ``--max-rate``). A service started with ``--record`` then logs its
results to MCAP: the "frames from MCAP recordings" path of the service.

The stream path keeps only the newest frames when the service falls behind, so replay
listens on ``spherefast/v1/<camera>/keypoints`` and says how many of the frames it sent came
back as results and how many the service dropped. With ``--wait`` it sends each frame
only once the result of the previous one is back: nothing is dropped, at the service's
pace (and no faster than ``--rate``).

Frames travel as they were recorded: Foxglove protobuf images and ROS 2 CDR
``sensor_msgs`` images byte for byte; other JPEG/PNG images (Foxglove JSON, ...) as a
``foxglove.CompressedImage`` around the same bytes; everything else as a
``foxglove.RawImage`` of the decoded pixels (mono8/bgr8).
"""

from __future__ import annotations

import argparse
import contextlib
import re
import sys
import threading
import time
from collections import Counter, OrderedDict, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

import zenoh
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

from .codec import (
    COMPRESSED_ENCODING,
    COMPRESSED_SCHEMA,
    RAW_ENCODING,
    RAW_SCHEMA,
    ROS_COMPRESSED_ENCODING,
    ROS_RAW_ENCODING,
    CodecError,
    Frame,
    WireAttachment,
    decode_keypoints,
    encode_raw_frame,
)
from .keys import camera_id_problem, key
from .live_view import FOXGLOVE_HOST, LiveViewError, add_foxglove_arguments
from .mcap_input import ImageMessage, McapImageReader, McapInputError
from .msgs import COMPRESSED_IMAGE_TYPE, IMAGE_TYPE
from .zenoh_config import ConfigError, ZenohSettings

_SUFFIXES = {
    "image_raw",
    "image",
    "compressed",
    "image_rect",
    "image_color",
    "image_mono",
    "image_rect_color",
}
_BAD_CHARS = re.compile(r"[^A-Za-z0-9_.-]")


class ReplayError(Exception):
    """Bad arguments or input for ``replay``."""


def camera_name(topic: str) -> str:
    """The service camera id for an image topic: ``/front/image_raw/compressed`` -> ``front``.

    Trailing image-ish components (``image_raw``, ``compressed``, ...) are dropped and the
    rest joined with ``_``; characters a camera id may not hold become ``_``.

    Example:
        >>> camera_name("/front/image_raw"), camera_name("/rig/left/image/compressed")
        ('front', 'rig_left')
    """
    parts = [p for p in topic.strip("/").split("/") if p]
    while parts and parts[-1] in _SUFFIXES:
        parts.pop()
    name = _BAD_CHARS.sub("_", "_".join(parts))[:64] or "camera"
    return name if name[0] not in ".-" else "_" + name[1:]


#: (channel message encoding, schema name) -> the Zenoh encoding of records sent as they are.
_AS_RECORDED = {
    ("protobuf", RAW_SCHEMA): RAW_ENCODING,
    ("protobuf", COMPRESSED_SCHEMA): COMPRESSED_ENCODING,
    ("cdr", IMAGE_TYPE): ROS_RAW_ENCODING,
    ("cdr", COMPRESSED_IMAGE_TYPE): ROS_COMPRESSED_ENCODING,
}


def frame_payload(msg: ImageMessage) -> tuple[bytes, str]:
    """``(payload, Zenoh encoding)`` of the frame for a decoded image message (see the
    module docstring)."""
    schema = msg.schema.name if msg.schema else ""
    encoding = _AS_RECORDED.get((msg.channel.message_encoding, schema))
    if encoding is not None:
        return bytes(msg.record.data), encoding
    if msg.compressed is not None:  # JPEG/PNG stays compressed: the same bytes, re-wrapped
        low = msg.compressed[0].lower()
        fmt = "jpeg" if "jpeg" in low or "jpg" in low else "png" if "png" in low else None
        if fmt is not None:
            out = CompressedImage(frame_id=msg.frame_id, format=fmt, data=msg.compressed[1])
            out.timestamp.FromNanoseconds(msg.stamp_ns)
            return out.SerializeToString(), COMPRESSED_ENCODING
    assert msg.image is not None
    return encode_raw_frame(msg.image, frame_id=msg.frame_id, stamp_ns=msg.stamp_ns), RAW_ENCODING


@dataclass
class ReplaySummary:
    """What a replay sent, and what came back.

    Attributes:
        published: frames sent, by camera.
        answered: of them, frames whose keypoints came back (matched by sequence).
        skipped: image messages not sent, by reason.
        tracked: whether results were listened for (``answered`` means something).
    """

    published: Counter = field(default_factory=Counter)
    answered: Counter = field(default_factory=Counter)
    skipped: Counter = field(default_factory=Counter)
    elapsed_s: float = 0.0
    complete: bool = True
    detail: str = ""
    tracked: bool = True

    @property
    def unanswered(self) -> Counter:
        """Frames sent with no result back (the service dropped them), by camera."""
        return Counter(
            {c: n - self.answered[c] for c, n in self.published.items() if n > self.answered[c]}
        )

    def lines(self) -> list[str]:
        """What to tell the user."""
        sent = ", ".join(f"{c}: {n}" for c, n in sorted(self.published.items())) or "nothing"
        out = [
            f"sent {sum(self.published.values())} frames in {self.elapsed_s:.2f} s "
            f"({sent}); {self.detail}"
        ]
        if self.skipped:
            out.append(f"skipped {dict(self.skipped)}")
        if not self.tracked or not self.published:
            return out
        lost = self.unanswered
        if not lost:
            out.append(f"the service answered all {sum(self.answered.values())} frames")
        elif not self.answered:
            out.append(
                "no result came back: is the service running, and may this session "
                "subscribe to spherefast/v1/<camera>/keypoints?"
            )
        else:
            by_cam = ", ".join(f"{c}: {n}" for c, n in sorted(lost.items()))
            out.append(
                f"the service answered {sum(self.answered.values())}; "
                f"{sum(lost.values())} frames got no result ({by_cam}): it keeps only "
                "its newest frames when it falls behind (stream_queue); replay --wait "
                "sends each frame once the previous one is answered"
            )
        return out


#: Frames kept per camera for the live view until their result is back (older ones were
#: dropped by the service's stream queue).
_LIVE_VIEW_FRAMES = 64


def _live_view_frame(msg: ImageMessage, payload: bytes, encoding: str, sequence: int) -> Frame:
    """The sent frame for the live view: its Foxglove message as sent, or (a ROS 2 frame,
    sent as CDR) the decoded pixels, which the live view sends as a ``RawImage``."""
    schema = {RAW_ENCODING: RAW_SCHEMA, COMPRESSED_ENCODING: COMPRESSED_SCHEMA}.get(encoding)
    assert msg.image is not None
    return Frame(
        msg.image,
        msg.frame_id,
        sequence,
        msg.stamp_ns,
        schema or RAW_SCHEMA,
        "",
        payload if schema else b"",
    )


class _Results:
    """Sequences of the keypoints that came back, by camera (Zenoh callbacks fill it).

    With a live view, each result is shown with the frame it answers (see :meth:`sent`).
    """

    def __init__(self, live_view: Any = None) -> None:
        self._cond = threading.Condition()
        self._seen: dict[str, set[int]] = defaultdict(set)
        self._last = time.monotonic()
        self._live_view = live_view
        self._frames: dict[str, OrderedDict[int, Frame]] = defaultdict(OrderedDict)

    def sent(self, camera: str, frame: Frame) -> None:
        """Keep ``frame`` until its result comes back (the newest few per camera)."""
        if self._live_view is None:
            return
        with self._cond:
            frames = self._frames[camera]
            frames[frame.sequence] = frame
            while len(frames) > _LIVE_VIEW_FRAMES:
                frames.popitem(last=False)

    def callback(self, camera: str) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            try:
                kps = decode_keypoints(sample.payload.to_bytes(), str(sample.encoding))
                seq = kps.sequence
            except CodecError:
                return
            with self._cond:
                self._seen[camera].add(seq)
                self._last = time.monotonic()
                self._cond.notify_all()
                frame = self._frames[camera].pop(seq, None)
            if frame is not None:  # a live view: LiveView.write never waits
                self._live_view.write(camera, frame, kps, None, time.time_ns())

        return on_sample

    def wait_for(self, camera: str, seq: int, timeout: float) -> bool:
        """Wait until the result of frame ``seq`` is back; False after ``timeout``."""
        with self._cond:
            return self._cond.wait_for(lambda: seq in self._seen[camera], timeout)

    def drain(self, sent: Counter, quiet_s: float) -> None:
        """Wait until every sent frame's result is back, or none came for ``quiet_s``."""
        with self._cond:
            self._last = max(self._last, time.monotonic())
            while not self._all_back(sent):
                left = self._last + quiet_s - time.monotonic()
                if left <= 0:
                    return
                self._cond.wait(left)

    def _all_back(self, sent: Counter) -> bool:
        return all(self.count(c, n) == n for c, n in sent.items())

    def count(self, camera: str, sent: int) -> int:
        """Results back for frames ``0 .. sent - 1`` of ``camera``."""
        return sum(1 for s in self._seen[camera] if 0 <= s < sent)


def run_replay(
    path: str,
    session: Any,
    *,
    rate: float | None = 1.0,
    topics: list[str] | None = None,
    cameras: dict[str, str] | None = None,
    wait_s: float = 5.0,
    wait_results: bool = False,
    result_timeout_s: float = 10.0,
    drain_s: float = 2.0,
    track_results: bool = True,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    log: TextIO | None = sys.stderr,
    live_view: Any = None,
) -> ReplaySummary:
    """Publish every image message of ``path`` on ``spherefast/v1/<camera>/image``.

    Args:
        path: the MCAP recording (damaged files: everything readable is sent).
        session: an open ``zenoh.Session``.
        rate: playback speed (2.0 = twice as fast); None publishes as fast as possible.
        topics: image topics to send (default: all).
        cameras: topic -> camera id overrides (default: :func:`camera_name`).
        wait_s: wait up to this long for a subscriber (the service) on each camera's key
            before its first frame; 0 does not wait.
        wait_results: send each frame only once the previous frame's result is back
            (nothing dropped); no faster than ``rate``.
        result_timeout_s: with ``wait_results``, how long to wait for one result before
            counting the frame as unanswered and going on.
        drain_s: at the end, wait for outstanding results until none came for this long.
        track_results: listen for results at all (``summary.answered``).
        clock, sleep: time sources (injectable for tests).
        log: where to say what is sent (None: silent).
        live_view: a :class:`~spherefast_service.live_view.LiveView`: each frame whose
            result comes back is shown there with its keypoints (needs ``track_results``).

    Raises:
        ReplayError: not an MCAP file, a non-positive rate, a camera name that is not a
            camera id, or two topics on one camera.
    """
    if rate is not None and not rate > 0:
        raise ReplayError(f"--rate must be positive, got {rate}")
    for topic, name in (cameras or {}).items():
        if (problem := camera_id_problem(name)) is not None:
            raise ReplayError(f"--camera {topic}={name}: the camera name {problem}")
    try:
        reader = McapImageReader(path, topics=topics)
    except McapInputError as exc:
        raise ReplayError(str(exc)) from exc
    cameras = dict(cameras or {})
    pubs: dict[str, Any] = {}
    subs: list[Any] = []
    results = _Results(live_view)
    owner: dict[str, str] = {}
    summary = ReplaySummary(tracked=track_results)
    seq: Counter = Counter()
    t0_log: int | None = None
    t0_wall = clock()
    warned = False
    try:
        for msg in reader:
            assert isinstance(msg, ImageMessage)
            if msg.skip_reason is not None:
                summary.skipped[msg.skip_reason] += 1
                continue
            cam = cameras.get(msg.topic) or camera_name(msg.topic)
            if owner.setdefault(cam, msg.topic) != msg.topic:
                raise ReplayError(
                    f"topics {owner[cam]} and {msg.topic} both map to camera "
                    f"{cam!r}; pass --camera TOPIC=NAME"
                )
            if cam not in pubs:
                if track_results:  # before the first frame, so no result is missed
                    subs.append(
                        session.declare_subscriber(key(cam, "keypoints"), results.callback(cam))
                    )
                pubs[cam] = _publisher(session, cam, wait_s, log)
                if log is not None:
                    print(f"{msg.topic} -> {key(cam, 'image')}", file=log)
            if rate is not None:
                if t0_log is None:
                    t0_log, t0_wall = msg.log_time_ns, clock()
                delay = t0_wall + (msg.log_time_ns - t0_log) / 1e9 / rate - clock()
                if delay > 0:
                    sleep(delay)
            payload, encoding = frame_payload(msg)
            attachment = WireAttachment(seq[cam], time.time_ns()).encode()
            if live_view is not None:  # before the put: its result may come back at once
                results.sent(cam, _live_view_frame(msg, payload, encoding, seq[cam]))
            pubs[cam].put(payload, encoding=encoding, attachment=attachment)
            if wait_results and track_results:
                if not results.wait_for(cam, seq[cam], result_timeout_s) and not warned:
                    warned = True
                    if log is not None:
                        print(
                            f"no result for frame {seq[cam]} of {cam} within "
                            f"{result_timeout_s:g} s; going on",
                            file=log,
                        )
            seq[cam] += 1
            summary.published[cam] += 1
        if track_results:
            results.drain(summary.published, 0.0 if wait_results else drain_s)
    finally:
        summary.elapsed_s = clock() - t0_wall
        summary.complete = reader.report.complete and not reader.report.skipped_chunks
        summary.detail = reader.report.describe()
        for c, n in summary.published.items():
            summary.answered[c] = results.count(c, n)
        for obj in [*pubs.values(), *subs]:
            obj.undeclare()
    return summary


def _publisher(session: Any, camera: str, wait_s: float, log: TextIO | None) -> Any:
    """Declare the camera's publisher; wait (up to ``wait_s``) until a subscriber matches."""
    pub = session.declare_publisher(key(camera, "image"))
    if wait_s > 0 and not pub.matching_status.matching:
        matched = threading.Event()
        listener = pub.declare_matching_listener(
            lambda status: matched.set() if status.matching else None
        )
        if not pub.matching_status.matching and not matched.wait(wait_s) and log is not None:
            print(
                f"no subscriber on {key(camera, 'image')} after {wait_s:g} s; sending anyway",
                file=log,
            )
        listener.undeclare()
    return pub


# CLI --------------------------------------------------------------------------------


def add_replay_arguments(p: argparse.ArgumentParser) -> None:
    """The ``replay`` subcommand's flags (``spherefast_service.cli`` registers the subcommand)."""
    p.add_argument("input", help="MCAP recording")
    speed = p.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=float, default=1.0, help="playback speed (default 1.0)")
    speed.add_argument("--max-rate", action="store_true", help="publish as fast as possible")
    p.add_argument(
        "--topic",
        action="append",
        dest="topics",
        metavar="TOPIC",
        help="image topic to send (repeatable; default: every image topic)",
    )
    p.add_argument(
        "--camera",
        action="append",
        default=[],
        metavar="TOPIC=NAME",
        help="camera id for a topic (default: derived from the topic name)",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint of the service (default tcp/127.0.0.1:7447)",
    )
    p.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 file (TLS, auth)")
    p.add_argument(
        "--wait",
        action="store_true",
        help="send each frame only once the service's result for the previous one is back "
        "(nothing dropped; no faster than --rate)",
    )
    p.add_argument(
        "--result-timeout",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="with --wait: how long to wait for one result before going on (default 10)",
    )
    p.add_argument(
        "--subscriber-timeout",
        type=float,
        default=5.0,
        metavar="SECONDS",
        help="seconds to wait for the service to subscribe (default 5)",
    )
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    add_foxglove_arguments(p)


def _live_view(args: argparse.Namespace) -> Any:
    """``--foxglove``'s live view (a context manager), or a null context without it."""
    if args.foxglove is None:
        return contextlib.nullcontext()
    from .live_view import LiveView

    return LiveView(args.foxglove, host=args.foxglove_host or FOXGLOVE_HOST)


def replay_main(args: argparse.Namespace) -> int:
    """Run ``replay`` from parsed arguments; 0 ok, 1 damaged input, 2 bad arguments,
    3 with ``--wait``: some frame got no result within ``--result-timeout``."""
    log = None if args.quiet else sys.stderr
    try:
        cams = dict(c.split("=", 1) for c in args.camera if "=" in c)
        if len(cams) != len(args.camera):
            raise ReplayError("--camera takes TOPIC=NAME")
        connect = tuple(args.connect or ["tcp/127.0.0.1:7447"])
        settings = ZenohSettings(
            mode="peer", connect=connect, config_file=args.zenoh_config, multicast_scouting=False
        )
        with zenoh.open(settings.to_zenoh()) as session, _live_view(args) as live:
            summary = run_replay(
                args.input,
                session,
                rate=None if args.max_rate else args.rate,
                topics=args.topics,
                cameras=cams,
                wait_s=args.subscriber_timeout,
                wait_results=args.wait,
                result_timeout_s=args.result_timeout,
                log=log,
                live_view=live,
            )
    except (ReplayError, ConfigError, zenoh.ZError, LiveViewError) as exc:
        print(f"spherefast-service replay: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    lines = summary.lines()
    if log is not None:
        print("\n".join(lines), file=log)
    elif summary.tracked and summary.unanswered:  # --quiet still says what was lost
        print(f"spherefast-service replay: {lines[-1]}", file=sys.stderr)
    if not summary.complete:
        return 1
    return 3 if args.wait and summary.unanswered else 0
