"""``spherefast-service process``: detect corners in every frame of an MCAP recording.

Three stages overlap, joined by bounded queues so memory stays flat on long files::

    reader thread (parse, decompress, decode image)  ->  main thread (detect)
        ->  writer thread (annotations, payload, chunk compression, file I/O)

Detection runs in the main thread so that Ctrl-C lands there. The output is written to a
temporary file of a fresh, unique name beside it (``OUT.mcap.<random>.partial``, created
exclusively, so it can never be an existing file such as the input) and renamed to
``OUT.mcap`` once finalised: at the end of the input, of a damaged input, or on Ctrl-C /
SIGTERM. Every path given (input, output, calibrations, mask, overlay) is checked up
front: no output may be an input or another output, and outputs must be writable. The
inputs are only ever opened for reading.

If the output cannot be written (a full disk, an overlay image that cannot be saved), the
run stops with a one-line message and exit status 2, and the temporary file is removed:
the input is untouched, so nothing is lost, and no partial output is left to be mistaken
for a complete one.

Exit status: 0 done; 1 the input is damaged (what was readable is in the output);
2 bad arguments, calibration or input file, or the output could not be written (nothing
written); 3 no frame could be processed; 130 interrupted (the output holds the frames
processed so far).
"""

from __future__ import annotations

import argparse
import os
import queue
import secrets
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, TextIO

import cv2
import numpy as np

from spherefast_warp import DetectorConfig, SphereFast, SphereFastError
from spherefast_warp.camera import load
from spherefast_warp.features import describe as describe_keypoints
from spherefast_warp.masks import load_mask
from spherefast_warp.overlay import draw_keypoints
from spherefast_warp.region_tracker import ValidRegionTracker
from spherefast_warp.valid_region import ring_reach_px

from .codec import Frame
from .codec.messages import keypoints_message
from .mcap_input import (
    ImageMessage,
    McapInputError,
    ReadReport,
)
from .progress import Progress
from .recorder import KeypointRecorder, RecorderError
from .rosbag2 import BagReader, image_topics, input_profile

EXIT_OK, EXIT_DAMAGED, EXIT_USAGE, EXIT_NOTHING, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
_END = object()


class ProcessError(Exception):
    """Bad arguments, calibration or input, or the output could not be written: no output
    was left behind."""


@dataclass
class ProcessOptions:
    """What to process and how (the ``process`` command's arguments)."""

    input: str
    output: str
    calib: dict[str | None, str]
    topics: list[str] | None = None
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    device: str | None = None
    mask: str | None = None
    auto_mask: bool = True
    force: bool = False
    copy_input: bool = False
    overlay: str | None = None
    queue_size: int = 8
    #: fill each result's sphere descriptors (``spherefast_warp.features.describe``)
    describe: bool = False


@dataclass
class ProcessSummary:
    """The outcome of a run (printed at the end, returned to callers and tests)."""

    frames: int = 0
    keypoints: int = 0
    skipped: Counter = field(default_factory=Counter)
    per_topic: Counter = field(default_factory=Counter)
    elapsed_s: float = 0.0
    interrupted: bool = False
    read: ReadReport = field(default_factory=ReadReport)
    exit_code: int = EXIT_OK
    #: seconds from the start until the first frame's result (ring tables, kernel loads)
    startup_s: float = 0.0
    #: topic -> "frames WxH, calibration WxH" for frames skipped as the wrong size
    mismatched: dict[str, str] = field(default_factory=dict)
    lines_extra: list[str] = field(default_factory=list)

    @property
    def steady_fps(self) -> float:
        """Frames per second after the first result (the start-up excluded; elapsed time
        counts from the start of the run, ring-table builds and kernel loads included)."""
        rest = self.elapsed_s - self.startup_s
        return (self.frames - 1) / rest if self.frames > 1 and rest > 0 else 0.0

    def lines(self) -> list[str]:
        """Human-readable summary lines."""
        per = self.keypoints / self.frames if self.frames else 0.0
        out = [
            f"{self.frames} frames in {self.elapsed_s:.2f} s: start-up {self.startup_s:.2f} s "
            f"(ring tables, kernels, first frame), then {self.steady_fps:.1f} fps; "
            f"{per:.0f} keypoints per frame"
        ]
        for topic in sorted(set(self.per_topic) | set(self.read.topics_found)):
            schema = self.read.topics_found.get(topic, "")
            out.append(f"  {topic} ({schema}): {self.per_topic[topic]} frames")
        if self.skipped:
            why = ", ".join(f"{k}: {v}" for k, v in sorted(self.skipped.items()))
            out.append(f"skipped {sum(self.skipped.values())} messages ({why})")
        for topic, sizes in sorted(self.mismatched.items()):
            out.append(f"  size-mismatch on {topic}: {sizes}")
        out.append(self.read.describe())
        if self.interrupted:
            out.append("interrupted: the output holds the frames processed so far")
        return out + self.lines_extra


def parse_calib(values: list[str]) -> dict[str | None, str]:
    """``FILE`` (every topic: key None) or ``TOPIC=FILE`` entries -> {topic: file}.

    Raises:
        ProcessError: two defaults, or a mapping for the same topic twice.
    """
    out: dict[str | None, str] = {}
    for v in values:
        topic, path = (None, v) if os.path.exists(v) or "=" not in v else v.split("=", 1)
        if topic in out:
            raise ProcessError(f"--calib given twice for {topic or 'all topics'}")
        out[topic] = path
    return out


def _check_paths(opts: ProcessOptions) -> None:
    """Refuse outputs that are inputs (or each other) and outputs that cannot be written.

    Raises:
        ProcessError: naming the two paths, or the output and why it cannot be written.
    """
    inputs = [("the input", opts.input)]
    inputs += [(f"the calibration {p}", p) for p in dict.fromkeys(opts.calib.values())]
    if opts.mask is not None:
        inputs.append(("the mask", opts.mask))
    outputs = [("-o", opts.output)] + ([("--overlay", opts.overlay)] if opts.overlay else [])
    for i, (flag, out) in enumerate(outputs):
        if os.path.isdir(out):
            raise ProcessError(f"{flag} {out} is a directory; give a file name")
        folder = os.path.dirname(os.path.abspath(out))
        if not os.path.isdir(folder):
            raise ProcessError(f"{flag} {out}: folder {folder} does not exist")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise ProcessError(f"{flag} {out}: folder {folder} is not writable")
        for what, path in inputs + [(f"the {f} file", o) for f, o in outputs[:i]]:
            if _same_file(out, path):
                raise ProcessError(f"{flag} {out} is {what} ({path}); it would be overwritten")
    if os.path.exists(opts.output) and not opts.force:
        raise ProcessError(f"-o {opts.output} exists; --force replaces it")
    if opts.overlay and not cv2.haveImageWriter(opts.overlay):
        raise ProcessError(
            f"--overlay {opts.overlay}: OpenCV cannot write that image format (use .png or .jpg)"
        )


def _same_file(a: str, b: str) -> bool:
    """Same path after resolving links, or the same file under two names (a hard link)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet)
        return False


def _temporary_output(output: str) -> str:
    """Create an empty file of a fresh name beside ``output``; return its path.

    ``O_EXCL`` guarantees a file that did not exist, so never one of the inputs (a run
    given ``rec.mcap.partial`` as input and ``rec.mcap`` as output used to truncate it).

    Raises:
        ProcessError: the folder does not take a new file.
    """
    for _ in range(100):
        path = f"{output}.{secrets.token_hex(4)}.partial"
        try:
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return path
        except FileExistsError:
            continue
        except OSError as exc:
            raise ProcessError(f"cannot create the output {path}: {exc.strerror}") from exc
    raise ProcessError(f"cannot find a free temporary name beside {output}")


def _remove(path: str) -> str:
    """Remove ``path`` if it is there; a phrase saying what happened to it."""
    try:
        os.remove(path)
    except FileNotFoundError:
        pass  # the recorder's discard removed it
    except OSError as exc:
        return f"the partial output {path} is left behind ({exc.strerror})"
    return f"nothing was written (the partial output {os.path.basename(path)} was removed)"


def _detectors(opts: ProcessOptions) -> tuple[dict[str, SphereFast], Callable[[str], Any]]:
    """Build one detector per distinct calibration file; returns (by file, lookup)."""
    by_file: dict[str, SphereFast] = {}
    for path in dict.fromkeys(opts.calib.values()):
        try:
            model = load(path)
            mask = None if opts.mask is None else load_mask(opts.mask, model.size_hw)
            by_file[path] = SphereFast(model, opts.detector, mask=mask, device=opts.device)
        except SphereFastError as exc:
            raise ProcessError(f"{path}: {exc}") from exc

    def lookup(topic: str) -> SphereFast | None:
        path = opts.calib.get(topic, opts.calib.get(None))
        return by_file.get(path) if path else None

    return by_file, lookup


def _put(q: queue.Queue, item: Any, stop: threading.Event) -> bool:
    while not stop.is_set():
        try:
            q.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False


def _reader(
    source: Iterator[Any], q: queue.Queue, stop: threading.Event, errors: list[BaseException]
) -> None:
    try:
        t0 = time.perf_counter()
        for item in source:
            t1 = time.perf_counter()
            if not _put(q, (item, t1 - t0, t1), stop):
                return
            t0 = time.perf_counter()
    except BaseException as exc:  # handed to the main thread, which re-raises it
        errors.append(exc)
    finally:
        _put(q, _END, stop)  # after a stop nobody reads the queue any more


def _writer(rec: Any, q: queue.Queue, errors: list[BaseException]) -> None:
    while True:
        item = q.get()
        if item is _END:
            return
        if errors:
            continue  # keep draining so the producer never blocks
        try:
            if item[0] == "copy":
                rec.copy(*item[1:])
            else:
                rec.write(*item[1:])
        except BaseException as exc:
            errors.append(exc)


def _announce_topics(
    opts: ProcessOptions, factory: Callable[[str], Any], say: Callable[[str], None]
) -> int | None:
    """Say which image topics the summary lists; return the frame total (None: unknown).

    Raises:
        ProcessError: a ``--topic`` the file's summary does not list.
    """
    listed = image_topics(opts.input)
    if listed is None:
        say(f"{opts.input} has no summary (unfinished or damaged); reading it front to back")
        return None
    chosen = [t for t in listed if opts.topics is None or t.topic in opts.topics]
    missing = sorted(set(opts.topics or []) - {t.topic for t in listed})
    if missing:
        have = ", ".join(t.topic for t in listed) or "none"
        raise ProcessError(
            f"topic(s) {', '.join(missing)} not in {opts.input} (image topics: {have})"
        )
    for t in chosen:
        cal = "" if factory(t.topic) else "  [no calibration: frames skipped]"
        say(f"found image topic {t.topic} ({t.schema_name}, {t.message_count} msgs){cal}")
    if any(t.message_count is None for t in chosen):
        return None
    return sum(t.message_count or 0 for t in chosen)


def _add_setup_metadata(
    rec: KeypointRecorder, opts: ProcessOptions, by_file: dict[str, SphereFast]
) -> None:
    """Calibrations (file text and model) and detector settings as MCAP metadata."""
    for topic, path in sorted(opts.calib.items(), key=lambda kv: kv[0] or ""):
        det = by_file.get(path)
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
        rec.add_metadata(
            "spherefast.calibration",
            {
                "topic": topic or "*",
                "file": os.path.basename(path),
                "calib_results.txt": text,
                "model": det.model.params() if det else {},
            },
        )
    settings = next(iter(by_file.values())).settings if by_file else {}
    rec.add_metadata("spherefast.detector", {**settings, "input": os.path.basename(opts.input)})


def run_process(
    opts: ProcessOptions,
    *,
    log: TextIO | None = sys.stderr,
    progress: bool | None = None,
    detector_factory: Callable[[str], Any] | None = None,
) -> ProcessSummary:
    """Process ``opts.input`` into ``opts.output``; see the module docstring.

    Args:
        opts: the run's options.
        log: where progress and messages go (None: silent).
        progress: draw the progress bar (None: when ``log`` is a terminal).
        detector_factory: topic -> detector (or None); for tests, instead of the
            calibration files.

    Returns:
        The :class:`ProcessSummary`, whose ``exit_code`` the CLI returns.

    Raises:
        ProcessError: bad arguments, calibration or input (nothing written).
        RecorderError: the output could not be written.
    """
    say = (lambda msg: print(msg, file=log)) if log is not None else (lambda msg: None)
    try:
        reader = BagReader(opts.input, topics=opts.topics, include_raw=opts.copy_input)
    except McapInputError as exc:
        raise ProcessError(str(exc)) from exc
    began = time.perf_counter()  # the start-up (ring tables, kernels) counts from here
    _check_paths(opts)
    by_file: dict[str, SphereFast] = {}
    if detector_factory is None:
        if not opts.calib:
            raise ProcessError("no calibration: pass --calib FILE or --calib TOPIC=FILE")
        by_file, detector_factory = _detectors(opts)
    total = _announce_topics(opts, detector_factory, say)

    summary = ProcessSummary()
    stop = threading.Event()
    errors: list[BaseException] = []
    q_in: queue.Queue = queue.Queue(maxsize=opts.queue_size)
    q_out: queue.Queue = queue.Queue(maxsize=opts.queue_size * 4)
    partial = _temporary_output(opts.output)
    rec = None
    try:
        rec = KeypointRecorder(partial, profile=input_profile(opts.input))
        _add_setup_metadata(rec, opts, by_file)
    except (RecorderError, OSError) as exc:
        _discard(rec)
        raise ProcessError(
            f"cannot write {opts.output}: {_os_reason(exc)}; {_remove(partial)}"
        ) from exc
    if progress is None:
        progress = log is not None and log.isatty()
    bar = Progress(total, log or sys.stderr, bool(progress) and log is not None)
    reader_t = threading.Thread(
        target=_reader, args=(iter(reader), q_in, stop, errors), name="mcap-reader", daemon=True
    )
    writer_errors: list[BaseException] = []
    writer_t = threading.Thread(
        target=_writer, args=(rec, q_out, writer_errors), name="mcap-writer", daemon=True
    )
    first_at: float | None = None
    frame_index: Counter = Counter()
    regions: dict[str, Any] | None = {} if opts.mask is None and opts.auto_mask else None
    failure: BaseException | None = None
    old_term = _sigterm_as_interrupt()
    reader_t.start()
    writer_t.start()
    try:
        while not writer_errors:
            item = q_in.get()
            if item is _END:
                break
            msg, decode_s, queued_at = item
            if not isinstance(msg, ImageMessage):
                q_out.put(("copy", msg.schema, msg.channel, msg.record))
                continue
            if opts.copy_input:
                q_out.put(("copy", msg.schema, msg.channel, msg.record))
            kps = _detect_one(
                msg, detector_factory, summary, frame_index, q_out, decode_s, queued_at, regions,
                describe=opts.describe,
            )  # fmt: skip
            if kps is not None and opts.overlay and summary.frames == 1 and msg.image is not None:
                _write_overlay(opts.overlay, msg.image, kps, msg.topic)
            if kps is not None and summary.frames == 1:
                first_at = time.perf_counter()
            bar.update(summary.frames)
    except KeyboardInterrupt:
        summary.interrupted = True
    except BaseException as exc:  # cleaned up below, then raised
        failure = exc
    finally:
        stop.set()
        _restore_sigterm(old_term)
        q_out.put(_END)
        writer_t.join()
        reader_t.join(timeout=5.0)
        bar.close(summary.frames)
        now = time.perf_counter()
        summary.elapsed_s = now - began
        summary.startup_s = (first_at if first_at is not None else now) - began
        summary.read = reader.report
        for det in by_file.values():
            det.close()
    failure = failure or (writer_errors[0] if writer_errors else None)
    if failure is None:
        try:
            for topic, tracker in sorted((regions or {}).items()):
                rec.add_metadata(
                    "spherefast.valid_region", {"topic": topic, **tracker.region.describe()}
                )
            rec.add_metadata(
                "spherefast.run",
                {
                    "frames": summary.frames,
                    "keypoints": summary.keypoints,
                    "skipped": dict(summary.skipped),
                    "input_complete": reader.report.complete,
                    "damaged_chunks": len(reader.report.skipped_chunks),
                    "interrupted": summary.interrupted,
                },
            )
            rec.close()
            os.replace(partial, opts.output)
        except (RecorderError, OSError) as exc:
            failure = exc
    if failure is not None:
        _discard(rec)
        gone = _remove(partial)
        if isinstance(failure, ProcessError):
            raise ProcessError(f"{failure}; {gone}") from failure
        if isinstance(failure, (RecorderError, OSError)):
            raise ProcessError(
                f"writing {opts.output} failed after {summary.frames} frames: "
                f"{_os_reason(failure)}; {gone}"
            ) from failure
        raise failure
    if errors:
        raise errors[0]
    summary.exit_code = _exit_code(summary)
    if summary.exit_code == EXIT_NOTHING:  # every message skipped: no empty file behind
        os.remove(opts.output)
        summary.lines_extra.append(f"no output written: nothing to detect in {opts.input}")
    if log is not None:
        for line in summary.lines():
            say(line)
    return summary


def _discard(rec: Any) -> None:
    """Close a recorder whose output is being thrown away; never raises."""
    if rec is None:
        return
    try:
        rec.discard()
    except (RecorderError, OSError):
        pass


def _os_reason(exc: BaseException) -> str:
    """``[Errno 28] No space left on device`` rather than a chain of wrappers."""
    while exc.__cause__ is not None and not isinstance(exc, OSError):
        exc = exc.__cause__
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.strerror} (errno {exc.errno})"
    return str(exc)


def _detect_one(
    msg: ImageMessage,
    factory: Callable[[str], Any],
    summary: ProcessSummary,
    frame_index: Counter,
    q_out: queue.Queue,
    decode_s: float,
    queued_at: float,
    regions: dict[str, Any] | None,
    *,
    describe: bool = False,
) -> Any:
    """Detect in one frame and queue its outputs; returns the keypoints, or None if skipped.

    With ``describe`` the keypoints are described (sphere descriptors, those the rim rule
    keeps): the result is a :class:`spherefast_warp.features.Features`, which reads like
    keypoints, and the message carries its angles and descriptors.

    ``regions`` (without ``--mask``, unless ``--no-auto-mask``): one valid-region tracker
    per topic, fitted to that topic's frames as they come (the same detector may serve
    several topics of one calibration)."""
    if msg.skip_reason is not None:
        summary.skipped[msg.skip_reason] += 1
        return None
    det = factory(msg.topic)
    if det is None:
        summary.skipped["no-calibration"] += 1
        return None
    assert msg.image is not None
    if tuple(msg.image.shape[:2]) != tuple(det.model.size_hw):
        summary.skipped["size-mismatch"] += 1
        (fh, fw), (ch, cw) = msg.image.shape[:2], det.model.size_hw
        summary.mismatched.setdefault(msg.topic, f"frames {fw}x{fh}, calibration {cw}x{ch}")
        return None
    mask = None
    if regions is not None and hasattr(det, "lut"):  # a SphereFast (not a test stand-in)
        tracker = regions.get(msg.topic)
        if tracker is None:
            reach = ring_reach_px(det.lut)
            tracker = regions[msg.topic] = ValidRegionTracker(det.model, ring_radius_px=reach)
        tracker.update(msg.image)
        mask = tracker.region.mask
    t0 = time.perf_counter()
    try:
        kps = det.detect(msg.image, mask=mask)
        if describe and isinstance(det, SphereFast):
            kps = describe_keypoints(det, msg.image, kps)
    except SphereFastError:
        summary.skipped["detector-error"] += 1
        return None
    t1 = time.perf_counter()
    seq = frame_index[msg.topic]
    frame_index[msg.topic] += 1
    frame = Frame(image=msg.image, frame_id=msg.frame_id, sequence=seq, stamp_ns=msg.stamp_ns)
    timing = {
        "queue_s": t0 - queued_at,
        "decode_s": decode_s,
        "detect_s": t1 - t0,
        "total_s": t1 - queued_at + decode_s,
    }
    payload = keypoints_message(
        kps,
        frame_id=msg.frame_id,
        sequence=seq,
        stamp_ns=msg.stamp_ns,
        settings=det.settings,
        timing=timing,
    )
    # The outputs keep the input message's times and sequence (log, publish, sequence).
    q_out.put(
        (
            "write",
            msg.topic,
            frame,
            payload,
            kps,
            msg.log_time_ns,
            msg.record.publish_time,
            msg.record.sequence,
        )
    )
    summary.frames += 1
    summary.keypoints += len(kps)
    summary.per_topic[msg.topic] += 1
    return kps


def _write_overlay(path: str, image: np.ndarray, kps: Any, topic: str) -> None:
    """Save ``image`` with its keypoints drawn (:func:`~spherefast_warp.overlay.draw_keypoints`).

    Raises:
        ProcessError: OpenCV could not write it (a full disk, a folder gone read-only).
    """
    try:
        ok = cv2.imwrite(path, draw_keypoints(image, kps.xy, label=f"{topic}: {len(kps)} corners"))
    except cv2.error as exc:
        raise ProcessError(f"cannot write the overlay image {path}: {exc}") from exc
    if not ok:
        raise ProcessError(f"cannot write the overlay image {path}")


def _exit_code(s: ProcessSummary) -> int:
    if s.interrupted:
        return EXIT_INTERRUPTED
    if not s.read.complete or s.read.skipped_chunks:
        return EXIT_DAMAGED
    if s.frames == 0:
        return EXIT_NOTHING
    return EXIT_OK


def _sigterm_as_interrupt() -> Any:
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, handler)


def _restore_sigterm(old: Any) -> None:
    if old is not None:
        signal.signal(signal.SIGTERM, old)


# CLI --------------------------------------------------------------------------------


def add_process_arguments(p: argparse.ArgumentParser) -> None:
    """The ``process`` subcommand's flags (``spherefast_service.cli`` registers the subcommand)."""
    p.add_argument("input", help="input MCAP file (never modified)")
    p.add_argument("-o", "--output", required=True, help="output MCAP file")
    p.add_argument(
        "--calib",
        action="append",
        required=True,
        metavar="[TOPIC=]FILE",
        help="calibration file (OCamCalib, OpenCV, ROS, Kalibr, Basalt, ...); "
        "FILE for every image topic, TOPIC=FILE for one (repeatable)",
    )
    p.add_argument(
        "--topic",
        action="append",
        dest="topics",
        metavar="TOPIC",
        help="image topic to process (repeatable; default: every image topic)",
    )
    p.add_argument("--device", default=None, help="Warp device: cpu, cuda:0 (default: auto)")
    p.add_argument(
        "--mask", metavar="PNG", help="detection mask image, non-zero = detect (the image circle)"
    )
    p.add_argument(
        "--auto-mask",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="without --mask, fit each topic's valid region (image circle, blind "
        "spot) to its frames [default: on]",
    )
    p.add_argument(
        "--copy-input",
        action="store_true",
        help="copy the input's channels into the output (view in Foxglove)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.add_argument("--overlay", metavar="PNG", help="also save the first frame with its corners")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.add_argument(
        "--describe",
        action="store_true",
        help="also write sphere descriptors (angles, 256-bit descriptors) with the keypoints",
    )
    DetectorConfig.add_arguments(p)


def process_main(args: argparse.Namespace) -> int:
    """Run ``process`` from parsed arguments; returns the exit status."""
    log = None if args.quiet else sys.stderr
    try:
        opts = ProcessOptions(
            input=args.input,
            output=args.output,
            calib=parse_calib(args.calib),
            topics=args.topics,
            detector=DetectorConfig.from_args(args),
            device=args.device,
            mask=args.mask,
            auto_mask=args.auto_mask,
            force=args.force,
            copy_input=args.copy_input,
            overlay=args.overlay,
            describe=args.describe,
        )
        summary = run_process(opts, log=log)
    except (ProcessError, RecorderError, SphereFastError) as exc:
        print(f"spherefast-service process: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.quiet and summary.exit_code not in (EXIT_OK, EXIT_INTERRUPTED):
        print(f"spherefast-service process: {summary.read.describe()}", file=sys.stderr)
    return summary.exit_code
