"""``spherefast-service process``: detect corners in every frame of an MCAP recording.

Three stages overlap, joined by bounded queues so memory stays flat on long files::

    reader thread (parse, decompress, decode image)  ->  main thread (detect)
        ->  writer thread (annotations, payload, chunk compression, file I/O)

Detection runs in the main thread so that Ctrl-C lands there; whatever the way out
(end of input, damaged input, Ctrl-C, SIGTERM, an error), the output is finalised and
renamed from ``OUT.mcap.partial`` to ``OUT.mcap``. The input is only ever opened for
reading.

Exit status: 0 done; 1 the input is damaged (what was readable is in the output);
2 bad arguments, calibration or input file (nothing written); 3 no frame could be
processed; 130 interrupted (the output holds the frames processed so far).
"""

from __future__ import annotations

import argparse
import os
import queue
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
from spherefast_warp.masks import load_mask
from spherefast_warp.overlay import draw_keypoints

from .codec import Frame, encode_keypoints
from .mcap_input import (
    ImageMessage,
    McapImageReader,
    McapInputError,
    ReadReport,
    summary_image_topics,
)
from .progress import Progress
from .recorder import KeypointRecorder, RecorderError

EXIT_OK, EXIT_DAMAGED, EXIT_USAGE, EXIT_NOTHING, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
_END = object()


class ProcessError(Exception):
    """Bad arguments, calibration or input: nothing was written."""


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
    copy_input: bool = False
    overlay: str | None = None
    queue_size: int = 8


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

    def lines(self) -> list[str]:
        """Human-readable summary lines."""
        fps = self.frames / self.elapsed_s if self.elapsed_s > 0 else 0.0
        per = self.keypoints / self.frames if self.frames else 0.0
        out = [f"{self.frames} frames in {self.elapsed_s:.2f} s ({fps:.1f} fps), "
               f"{per:.0f} keypoints per frame"]  # fmt: skip
        for topic in sorted(set(self.per_topic) | set(self.read.topics_found)):
            schema = self.read.topics_found.get(topic, "")
            out.append(f"  {topic} ({schema}): {self.per_topic[topic]} frames")
        if self.skipped:
            why = ", ".join(f"{k}: {v}" for k, v in sorted(self.skipped.items()))
            out.append(f"skipped {sum(self.skipped.values())} messages ({why})")
        out.append(self.read.describe())
        if self.interrupted:
            out.append("interrupted: the output holds the frames processed so far")
        return out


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


def _reader(source: Iterator[Any], q: queue.Queue, stop: threading.Event,
            errors: list[BaseException]) -> None:  # fmt: skip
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


def _writer(rec: KeypointRecorder, q: queue.Queue, errors: list[BaseException]) -> None:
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


def _announce_topics(opts: ProcessOptions, factory: Callable[[str], Any],
                     say: Callable[[str], None]) -> int | None:  # fmt: skip
    """Say which image topics the summary lists; return the frame total (None: unknown).

    Raises:
        ProcessError: a ``--topic`` the file's summary does not list.
    """
    listed = summary_image_topics(opts.input)
    if listed is None:
        say(f"{opts.input} has no summary (unfinished or damaged); reading it front to back")
        return None
    chosen = [t for t in listed if opts.topics is None or t.topic in opts.topics]
    missing = sorted(set(opts.topics or []) - {t.topic for t in listed})
    if missing:
        have = ", ".join(t.topic for t in listed) or "none"
        raise ProcessError(f"topic(s) {', '.join(missing)} not in {opts.input} "
                           f"(image topics: {have})")  # fmt: skip
    for t in chosen:
        cal = "" if factory(t.topic) else "  [no calibration: frames skipped]"
        say(f"found image topic {t.topic} ({t.schema_name}, {t.message_count} msgs){cal}")
    if any(t.message_count is None for t in chosen):
        return None
    return sum(t.message_count or 0 for t in chosen)


def _add_setup_metadata(rec: KeypointRecorder, opts: ProcessOptions,
                        by_file: dict[str, SphereFast]) -> None:  # fmt: skip
    """Calibrations (file text and model) and detector settings as MCAP metadata."""
    for topic, path in sorted(opts.calib.items(), key=lambda kv: kv[0] or ""):
        det = by_file.get(path)
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
        rec.add_metadata("spherefast.calibration", {
            "topic": topic or "*", "file": os.path.basename(path), "calib_results.txt": text,
            "model": det.model.params() if det else {}})  # fmt: skip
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
    if (
        os.path.exists(opts.output)
        and os.path.exists(opts.input)
        and os.path.samefile(opts.input, opts.output)
    ):
        raise ProcessError("the output would overwrite the input")
    try:
        reader = McapImageReader(opts.input, topics=opts.topics, include_raw=opts.copy_input)
    except McapInputError as exc:
        raise ProcessError(str(exc)) from exc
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
    rec = KeypointRecorder(opts.output, atomic=True)
    _add_setup_metadata(rec, opts, by_file)
    if progress is None:
        progress = log is not None and log.isatty()
    bar = Progress(total, log or sys.stderr, bool(progress) and log is not None)
    reader_t = threading.Thread(target=_reader, args=(iter(reader), q_in, stop, errors),
                                name="mcap-reader", daemon=True)  # fmt: skip
    writer_errors: list[BaseException] = []
    writer_t = threading.Thread(target=_writer, args=(rec, q_out, writer_errors),
                                name="mcap-writer", daemon=True)  # fmt: skip
    start = time.perf_counter()
    frame_index: Counter = Counter()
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
            kps = _detect_one(msg, detector_factory, summary, frame_index, q_out,
                              decode_s, queued_at)  # fmt: skip
            if kps is not None and opts.overlay and summary.frames == 1:
                _write_overlay(opts.overlay, msg.image, kps)
            bar.update(summary.frames)
    except KeyboardInterrupt:
        summary.interrupted = True
    finally:
        stop.set()
        _restore_sigterm(old_term)
        q_out.put(_END)
        writer_t.join()
        reader_t.join(timeout=5.0)
        bar.close(summary.frames)
        summary.elapsed_s = time.perf_counter() - start
        summary.read = reader.report
        try:
            rec.add_metadata("spherefast.run", {
                "frames": summary.frames, "keypoints": summary.keypoints,
                "skipped": dict(summary.skipped), "input_complete": reader.report.complete,
                "damaged_chunks": len(reader.report.skipped_chunks),
                "interrupted": summary.interrupted})  # fmt: skip
        finally:
            rec.close()
        for det in by_file.values():
            det.close()
    if writer_errors:
        first = writer_errors[0]
        raise RecorderError(f"writing {opts.output} failed: {first}") from first
    if errors:
        raise errors[0]
    summary.exit_code = _exit_code(summary)
    if log is not None:
        for line in summary.lines():
            say(line)
    return summary


def _detect_one(msg: ImageMessage, factory: Callable[[str], Any], summary: ProcessSummary,
                frame_index: Counter, q_out: queue.Queue, decode_s: float,
                queued_at: float) -> Any:  # fmt: skip
    """Detect in one frame and queue its outputs; returns the keypoints, or None if skipped."""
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
        return None
    t0 = time.perf_counter()
    try:
        kps = det.detect(msg.image)
    except SphereFastError:
        summary.skipped["detector-error"] += 1
        return None
    t1 = time.perf_counter()
    seq = frame_index[msg.topic]
    frame_index[msg.topic] += 1
    frame = Frame(image=msg.image, frame_id=msg.frame_id, sequence=seq, stamp_ns=msg.stamp_ns)
    timing = {"queue_s": t0 - queued_at, "decode_s": decode_s, "detect_s": t1 - t0,
              "total_s": t1 - queued_at + decode_s}  # fmt: skip
    payload = encode_keypoints(kps, frame_id=msg.frame_id, sequence=seq, stamp_ns=msg.stamp_ns,
                               settings=det.settings, timing=timing)  # fmt: skip
    q_out.put(("write", msg.topic, frame, payload, kps, msg.log_time_ns))
    summary.frames += 1
    summary.keypoints += len(kps)
    summary.per_topic[msg.topic] += 1
    return kps


def _write_overlay(path: str, image: np.ndarray, kps: Any) -> None:
    """Save ``image`` with its keypoints drawn (:func:`~spherefast_warp.overlay.draw_keypoints`)."""
    if not cv2.imwrite(path, draw_keypoints(image, kps.xy)):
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
    p.add_argument("--calib", action="append", required=True, metavar="[TOPIC=]FILE",
                   help="calibration file (OCamCalib, OpenCV, ROS, Kalibr, Basalt, ...); "
                        "FILE for every image topic, TOPIC=FILE for one (repeatable)")  # fmt: skip
    p.add_argument(
        "--topic",
        action="append",
        dest="topics",
        metavar="TOPIC",
        help="image topic to process (repeatable; default: every image topic)",
    )
    p.add_argument("--device", default=None, help="Warp device: cpu, cuda:0 (default: auto)")
    p.add_argument("--mask", metavar="PNG",
                   help="detection mask image, non-zero = detect (the image circle)")  # fmt: skip
    p.add_argument(
        "--copy-input",
        action="store_true",
        help="copy the input's channels into the output (view in Foxglove)",
    )
    p.add_argument("--overlay", metavar="PNG", help="also save the first frame with its corners")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    DetectorConfig.add_arguments(p)


def process_main(args: argparse.Namespace) -> int:
    """Run ``process`` from parsed arguments; returns the exit status."""
    log = None if args.quiet else sys.stderr
    try:
        opts = ProcessOptions(input=args.input, output=args.output,
                              calib=parse_calib(args.calib), topics=args.topics,
                              detector=DetectorConfig.from_args(args), device=args.device,
                              mask=args.mask, copy_input=args.copy_input,
                              overlay=args.overlay)  # fmt: skip
        summary = run_process(opts, log=log)
    except (ProcessError, RecorderError, SphereFastError) as exc:
        print(f"spherefast-service process: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.quiet and summary.exit_code not in (EXIT_OK, EXIT_INTERRUPTED):
        print(f"spherefast-service process: {summary.read.describe()}", file=sys.stderr)
    return summary.exit_code
