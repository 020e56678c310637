"""``spherefast-service replay``: publish a recording's frames to a running service.

Each image message becomes a frame payload (:mod:`spherefast_service.codec`) on
``spherefast/<camera>/image``, at its original timing scaled by ``--rate`` (or as fast as
possible with ``--max-rate``). A service started with ``--record`` then logs its
results to MCAP: the "frames from MCAP recordings" path of the service.

Frames travel as compactly as they were recorded: Foxglove protobuf images byte for
byte; ROS 2 JPEG/PNG ``CompressedImage`` as a ``foxglove.CompressedImage`` around the
same bytes; everything else as a ``foxglove.RawImage`` of the decoded pixels (mono8/bgr8).
"""

from __future__ import annotations

import argparse
import re
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

import zenoh
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

from .codec import COMPRESSED_SCHEMA, RAW_SCHEMA, encode_raw_frame, wrap_frame_message
from .keys import key
from .mcap_input import ImageMessage, McapImageReader, McapInputError
from .zenoh_config import ConfigError, ZenohSettings

_SUFFIXES = {"image_raw", "image", "compressed", "image_rect", "image_color", "image_mono",
             "image_rect_color"}  # fmt: skip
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


def frame_payload(msg: ImageMessage, sequence: int) -> bytes:
    """The service frame payload for a decoded image message (see the module docstring)."""
    schema = msg.schema.name if msg.schema else ""
    if msg.channel.message_encoding == "protobuf" and schema in (RAW_SCHEMA, COMPRESSED_SCHEMA):
        return wrap_frame_message(schema, msg.record.data, sequence=sequence)
    if msg.compressed is not None:
        low = msg.compressed[0].lower()
        fmt = "jpeg" if "jpeg" in low or "jpg" in low else "png" if "png" in low else None
        if fmt is not None:
            out = CompressedImage(frame_id=msg.frame_id, format=fmt, data=msg.compressed[1])
            out.timestamp.FromNanoseconds(msg.stamp_ns)
            return wrap_frame_message(COMPRESSED_SCHEMA, out.SerializeToString(),
                                      sequence=sequence)  # fmt: skip
    assert msg.image is not None
    return encode_raw_frame(msg.image, frame_id=msg.frame_id, sequence=sequence,
                            stamp_ns=msg.stamp_ns)  # fmt: skip


@dataclass
class ReplaySummary:
    """What a replay sent."""

    published: Counter = field(default_factory=Counter)
    skipped: Counter = field(default_factory=Counter)
    elapsed_s: float = 0.0
    complete: bool = True
    detail: str = ""


def run_replay(
    path: str,
    session: Any,
    *,
    rate: float | None = 1.0,
    topics: list[str] | None = None,
    cameras: dict[str, str] | None = None,
    wait_s: float = 5.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    log: TextIO | None = sys.stderr,
) -> ReplaySummary:
    """Publish every image message of ``path`` on ``spherefast/<camera>/image``.

    Args:
        path: the MCAP recording (damaged files: everything readable is sent).
        session: an open ``zenoh.Session``.
        rate: playback speed (2.0 = twice as fast); None publishes as fast as possible.
        topics: image topics to send (default: all).
        cameras: topic -> camera id overrides (default: :func:`camera_name`).
        wait_s: wait up to this long for a subscriber (the service) on each camera's key
            before its first frame; 0 does not wait.
        clock, sleep: time sources (injectable for tests).
        log: where to say what is sent (None: silent).

    Raises:
        ReplayError: not an MCAP file, a non-positive rate, or two topics on one camera.
    """
    if rate is not None and not rate > 0:
        raise ReplayError(f"--rate must be positive, got {rate}")
    try:
        reader = McapImageReader(path, topics=topics)
    except McapInputError as exc:
        raise ReplayError(str(exc)) from exc
    cameras = dict(cameras or {})
    pubs: dict[str, Any] = {}
    owner: dict[str, str] = {}
    summary = ReplaySummary()
    seq: Counter = Counter()
    t0_log: int | None = None
    t0_wall = clock()
    for msg in reader:
        assert isinstance(msg, ImageMessage)
        if msg.skip_reason is not None:
            summary.skipped[msg.skip_reason] += 1
            continue
        cam = cameras.get(msg.topic) or camera_name(msg.topic)
        if owner.setdefault(cam, msg.topic) != msg.topic:
            raise ReplayError(f"topics {owner[cam]} and {msg.topic} both map to camera {cam!r};"
                              " pass --camera TOPIC=NAME")  # fmt: skip
        if cam not in pubs:
            pubs[cam] = _publisher(session, cam, wait_s, log)
            if log is not None:
                print(f"{msg.topic} -> {key(cam, 'image')}", file=log)
        if rate is not None:
            if t0_log is None:
                t0_log, t0_wall = msg.log_time_ns, clock()
            delay = t0_wall + (msg.log_time_ns - t0_log) / 1e9 / rate - clock()
            if delay > 0:
                sleep(delay)
        pubs[cam].put(frame_payload(msg, seq[cam]))
        seq[cam] += 1
        summary.published[cam] += 1
    summary.elapsed_s = clock() - t0_wall
    summary.complete = reader.report.complete and not reader.report.skipped_chunks
    summary.detail = reader.report.describe()
    for pub in pubs.values():
        pub.undeclare()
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
            print(f"no subscriber on {key(camera, 'image')} after {wait_s:g} s; sending anyway",
                  file=log)  # fmt: skip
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
        type=float,
        default=5.0,
        help="seconds to wait for the service to subscribe (default 5)",
    )
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")


def replay_main(args: argparse.Namespace) -> int:
    """Run ``replay`` from parsed arguments; 0 ok, 1 damaged input, 2 bad arguments."""
    log = None if args.quiet else sys.stderr
    try:
        cams = dict(c.split("=", 1) for c in args.camera if "=" in c)
        if len(cams) != len(args.camera):
            raise ReplayError("--camera takes TOPIC=NAME")
        connect = tuple(args.connect or ["tcp/127.0.0.1:7447"])
        settings = ZenohSettings(mode="peer", connect=connect, config_file=args.zenoh_config,
                                 multicast_scouting=False)  # fmt: skip
        with zenoh.open(settings.to_zenoh()) as session:
            summary = run_replay(args.input, session, rate=None if args.max_rate else args.rate,
                                 topics=args.topics, cameras=cams, wait_s=args.wait,
                                 log=log)  # fmt: skip
    except (ReplayError, ConfigError, zenoh.ZError) as exc:
        print(f"spherefast-service replay: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    if log is not None:
        sent = ", ".join(f"{c}: {n}" for c, n in sorted(summary.published.items())) or "nothing"
        print(f"sent {sum(summary.published.values())} frames in {summary.elapsed_s:.2f} s "
              f"({sent}); {summary.detail}", file=log)  # fmt: skip
        if summary.skipped:
            print(f"skipped {dict(summary.skipped)}", file=log)
    return 0 if summary.complete else 1
