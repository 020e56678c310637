"""The device-resident pipeline against its targets, every baseline measured in the same run.

    python benchmarks/pipeline.py --device cuda:0 --json out.json
    python benchmarks/pipeline.py --device cpu --quick

For each frame size and detector (the default fast9, and fast12: ``n=12``, which
``ring="auto"`` turns into the wide circle) it measures, as medians after warm-up:

* ``detect``: end to end, a host uint8 frame in, final ``Keypoints`` with bearings out;
* ``kernels``: every kernel of one detection (score, NMS, merge, order, bearings) without
  the copies (CUDA: a captured graph timed with events);
* ``h2d``: the pinned host-to-device copy of the frame (CUDA);
* ``post``: the post-processing alone (merge, order, truncation, bearings, download);
* ``opencv``: OpenCV's FAST-9 with NMS on the same image on this machine's CPU;
* ``batch``: :meth:`SphereFast.detect_batch` throughput (CUDA), frames per second;

and prints each target of the device-pipeline issue with the measured figure and the
ratio that decides it. Speed is never asserted in tests; this is where it is checked.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spherefast_warp import EquidistantModel, SphereFast  # noqa: E402
from spherefast_warp.bench import (  # noqa: E402
    _event_time,
    _h2d_time,
    _median_time,
    machine,
    synthetic_scene,  # noqa: E402
)
from spherefast_warp.detector import CUDA_POST_THREADS  # noqa: E402
from spherefast_warp.device import resolve_device  # noqa: E402


def _post_time(det: SphereFast, img: np.ndarray, repeat: int) -> float:
    """The post-processing kernels and the download alone, on a frame's candidates."""
    cfg, stage = det._frame(())
    spread = det._spread_plan(cfg, stage).mode != "top"  # what a frame of cfg runs
    ws = det._workspace()
    det.detect(img)  # leaves the frame's candidates in the workspace
    if det.device == "cpu":
        counts = ws.count.numpy().copy()
        found = int(counts.sum())

        def post() -> None:
            ws.counters.zero_()
            ws.count.numpy()[:] = counts
            det._launch_post(ws, 1, spread=spread)
            det._keypoints(ws.rows.numpy(), int(ws.total.numpy()[0]), cfg)

        return _median_time(post, repeat) if found else 0.0
    with wp.ScopedDevice(det.device), wp.ScopedStream(ws.stream):
        with wp.ScopedCapture(device=det.device, stream=ws.stream) as cap:
            ws.counters[len(det._bands) :].zero_()  # keep the band counts
            det._launch_post(ws, CUDA_POST_THREADS, stream=ws.stream, spread=spread)
    return _event_time(lambda: wp.capture_launch(cap.graph, stream=ws.stream), ws.stream, repeat)


def bench(
    size_hw: tuple[int, int], device: str, repeat: int, batch: int, folder: Path | None
) -> list[dict[str, Any]]:
    h, w = size_hw
    model = EquidistantModel.from_fov(190.0, size_hw=size_hw)
    img = synthetic_scene(size_hw, folder)
    fd = cv2.FastFeatureDetector.create(20, True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)
    opencv = _median_time(lambda: fd.detect(img), repeat)
    h2d = _h2d_time(device, img, repeat) if device != "cpu" else None
    rows = []
    for name, opts in (("fast9", {}), ("fast12", {"n": 12})):
        t0 = time.perf_counter()
        det = SphereFast(model, device=device, **opts)
        start = time.perf_counter() - t0
        t0 = time.perf_counter()
        kps = det.detect(img)
        first = time.perf_counter() - t0
        row: dict[str, Any] = {
            "size": f"{w}x{h}",
            "detector": name,
            "ring": det.ring,
            "keypoints": len(kps),
            "start_s": start,
            "first_detect_s": first,
            "detect_s": _median_time(lambda d=det: d.detect(img), repeat),
            "opencv_s": opencv,
            "h2d_s": h2d,
        }
        from spherefast_warp.bench import _kernel_time

        row["kernels_s"] = _kernel_time(det, img, repeat)
        row["post_s"] = _post_time(det, img, repeat)
        ws = det._workspace()
        row["raw_detections"] = int(ws.count.numpy().sum()) if device == "cpu" else None
        if device != "cpu" and batch:
            frames = np.stack([img] * batch)
            det.detect_batch(frames)
            run = lambda d=det, f=frames: d.detect_batch(f)  # noqa: E731
            row["batch_fps"] = batch / _median_time(run, 5, 1)
        rows.append(row)
        det.close()
    return rows


def targets(rows: list[dict[str, Any]], device: str) -> list[str]:
    """Each target of the device-pipeline issue, with its measured figure."""
    out = []

    def line(ok: bool, text: str) -> None:
        out.append(f"[{'met' if ok else 'MISSED'}] {text}")

    for r in rows:
        us = r["detect_s"] * 1e6
        tag = f"{r['size']} {r['detector']}"
        if device == "cpu":
            if r["size"] == "640x480":
                line(
                    r["post_s"] <= 0.2e-3,
                    f"{tag}: host post-processing {r['post_s'] * 1e3:.3f}"
                    f" ms <= 0.2 ms ({r['raw_detections']} raw detections)",
                )
            continue
        if r["size"] == "640x480":
            line(us <= 150, f"{tag}: detect {us:.0f} us <= 150 us")
            line(r["kernels_s"] <= 30e-6, f"{tag}: kernels {r['kernels_s'] * 1e6:.0f} us <= 30 us")
            if "batch_fps" in r:
                line(
                    r["batch_fps"] >= 5000,
                    f"{tag}: detect_batch {r['batch_fps']:.0f} frames/s >= 5000",
                )
        if r["size"] == "2048x2048":
            ratio = r["detect_s"] / r["h2d_s"]
            line(
                ratio <= 1.5,
                f"{tag}: detect {us:.0f} us = {ratio:.2f}x the pinned H2D copy "
                f"({r['h2d_s'] * 1e6:.0f} us) <= 1.5x",
            )
            line(
                r["kernels_s"] <= 200e-6, f"{tag}: kernels {r['kernels_s'] * 1e6:.0f} us <= 200 us"
            )
        speedup = r["opencv_s"] / r["detect_s"]
        line(
            speedup >= 10,
            f"{tag}: {speedup:.1f}x OpenCV FAST-9 on this CPU "
            f"({r['opencv_s'] * 1e3:.2f} ms) >= 10x",
        )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default=None, help="cpu or cuda:0 (default: CUDA if present)")
    p.add_argument("--sizes", nargs="*", default=["640x480", "2048x2048"], help="WxH")
    p.add_argument("--repeat", type=int, default=200, help="timed runs per figure (median)")
    p.add_argument("--batch", type=int, default=256, help="frames per detect_batch (CUDA)")
    p.add_argument("--quick", action="store_true", help="640x480 only, 30 runs")
    p.add_argument("--scene-dir", default=None, help="cache of rendered scenes (PNG)")
    p.add_argument("--json", help="write every figure and the machine here")
    a = p.parse_args(argv)
    device = resolve_device(a.device)
    if a.quick:
        a.sizes, a.repeat = ["640x480"], 30
    folder = Path(a.scene_dir) if a.scene_dir else None
    rows: list[dict[str, Any]] = []
    for i, s in enumerate(a.sizes):
        w, _, h = s.lower().partition("x")
        print(f"[{i + 1} of {len(a.sizes)}] {s} on {device} ...", flush=True)
        rows.extend(bench((int(h), int(w)), device, a.repeat, a.batch, folder))
    info = machine(device)
    print(f"{info.get('gpu', info['cpu'])}, {info['cores']} cores, {info['date']}")
    hdr = [
        "size",
        "detector",
        "ring",
        "kps",
        "detect ms",
        "kernels ms",
        "post ms",
        "OpenCV ms",
        "OpenCV/ours",
        "H2D ms",
        "batch fps",
        "start s",
        "first detect s",
    ]
    print("| " + " | ".join(hdr) + " |\n|" + "---|" * len(hdr))
    for r in rows:
        cells = [
            r["size"],
            r["detector"],
            r["ring"],
            str(r["keypoints"]),
            f"{r['detect_s'] * 1e3:.3f}",
            f"{r['kernels_s'] * 1e3:.3f}",
            f"{r['post_s'] * 1e3:.3f}",
            f"{r['opencv_s'] * 1e3:.3f}",
            f"{r['opencv_s'] / r['detect_s']:.2f}",
            "-" if r["h2d_s"] is None else f"{r['h2d_s'] * 1e3:.3f}",
            f"{r['batch_fps']:.0f}" if "batch_fps" in r else "-",
            f"{r['start_s']:.2f}",
            f"{r['first_detect_s']:.2f}",
        ]
        print("| " + " | ".join(cells) + " |")
    print("\n".join(targets(rows, device)))
    if a.json:
        Path(a.json).write_text(json.dumps({"machine": info, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
