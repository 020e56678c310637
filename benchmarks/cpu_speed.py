"""CPU detection against OpenCV's FAST-9, and against our per-pixel kernel, in one run.

    python benchmarks/cpu_speed.py                      # every scene, threads 1, 2 and all
    python benchmarks/cpu_speed.py --quick --json out.json

For each scene (checkerboard rooms through a 190-degree lens at 640x480, 1024x768 and
2048x2048; real fisheye frames from ``../shared/datasets`` when present: the 752x480
office, the 1440x1440 Kodak SP360 and a 1280x720 webcam frame), detector (the default
fast9 and fast12) and thread count, it checks that the CPU detector (its sparse path: the
native row kernels of ``kernels/native_rows.py``) finds exactly the corners of the
per-pixel Warp kernel (``_cpu_prefilter = False``), then times, interleaved round by round
so a loaded machine slows all three alike: ``SphereFast.detect`` as shipped, the per-pixel
kernel, and OpenCV's FAST-9 with NMS at the same threshold on the same image. The table
gives the medians and the ratio ours / OpenCV (issue 18's target: <= 3), in wall clock
and in process CPU time (which other loads on the machine disturb less; with 2 threads it
adds both up). Speed is never asserted in tests.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spherefast_warp import EquidistantModel, SphereFast  # noqa: E402
from spherefast_warp.bench import REAL, race, synthetic_scene  # noqa: E402
from spherefast_warp.camera import load  # noqa: E402
from spherefast_warp.camera.base import CameraModel  # noqa: E402
from spherefast_warp.evaluation.datasets import shared_datasets_dir  # noqa: E402

#: Target of issue 18: default CPU detect at most this many times OpenCV's FAST-9.
TARGET_RATIO = 3.0
DETECTORS = (("fast9", {}), ("fast12", {"n": 12}))
WEBCAM_720P = "vivekmudgal-fisheye-webcam/scene_images_1280x720/2016-05-13-033533.jpg"


def scenes(quick: bool, folder: Path | None) -> list[tuple[str, CameraModel, np.ndarray]]:
    sizes = [(480, 640)] if quick else [(480, 640), (768, 1024), (2048, 2048)]
    out = []
    for h, w in sizes:
        model = EquidistantModel.from_fov(190.0, size_hw=(h, w))
        out.append((f"synthetic {w}x{h}", model, synthetic_scene((h, w), folder)))
    shared = shared_datasets_dir()
    for name, calib, image in REAL if shared is not None else ():
        img = cv2.imread(str(shared / image), cv2.IMREAD_GRAYSCALE)
        if img is not None and not (quick and img.size > 1_000_000):
            out.append((name, load(shared / calib), img))
    if shared is not None and not quick:
        # a real 1280x720 frame (issue 18's 1032x778 class); its camera was calibrated at
        # 640x480 only, so a 190-degree equidistant model of its size gives the rings
        img = cv2.imread(str(shared / WEBCAM_720P), cv2.IMREAD_GRAYSCALE)
        if img is not None:
            model = EquidistantModel.from_fov(190.0, size_hw=img.shape[:2])
            out.append(("real 1280x720 webcam (uncalibrated, 190deg model)", model, img))
    return out


def measure(
    name: str, model: CameraModel, img: np.ndarray, threads: list[int], rounds: int
) -> list[dict[str, Any]]:
    fd = cv2.FastFeatureDetector_create(20, True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)
    inner = max(1, int(2_000_000 // img.size))
    rows = []
    for label, opts in DETECTORS:
        for t in threads:
            det = SphereFast(model, device="cpu", threads=t, **opts)
            det._cpu_prefilter = False
            old = det.detect(img)
            det._cpu_prefilter = True
            new = det.detect(img)
            same = bool(
                np.array_equal(old.pixels, new.pixels)
                and np.array_equal(old.xy, new.xy)
                and np.array_equal(old.scores, new.scores)
            )
            h, w = model.size_hw

            def run(flag: bool, d: SphereFast = det) -> None:
                d._cpu_prefilter = flag
                d.detect(img)

            r = race(
                {
                    "opencv": lambda: fd.detect(img),
                    "ours": lambda: run(True),
                    "per_pixel": lambda: run(False),
                },
                rounds,
                inner,
            )
            det._cpu_prefilter = True
            det.close()
            rows.append(
                {
                    "scene": name,
                    "size": f"{w}x{h}",
                    "detector": label,
                    "ring": det.ring,
                    "threads": t,
                    "keypoints": len(new),
                    "identical": same,
                    "opencv_s": r["opencv"][0],
                    "ours_s": r["ours"][0],
                    "per_pixel_s": r["per_pixel"][0],
                    "ratio": r["ours"][0] / r["opencv"][0],
                    "per_pixel_ratio": r["per_pixel"][0] / r["opencv"][0],
                    "opencv_cpu_s": r["opencv"][1],
                    "ours_cpu_s": r["ours"][1],
                    "cpu_ratio": r["ours"][1] / r["opencv"][1],
                }
            )
            print(_line(rows[-1]), flush=True)
    return rows


HEADER = (
    "| scene | detector | ring | threads | kps | same corners "
    "| OpenCV ms | ours ms | per-pixel ms | ours/OpenCV | per-pixel/OpenCV "
    "| CPU time ours/OpenCV | <= 3x |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def _line(r: dict[str, Any]) -> str:
    return (
        f"| {r['scene']} | {r['detector']} | {r['ring']} | {r['threads']} | {r['keypoints']} "
        f"| {'yes' if r['identical'] else 'NO'} "
        f"| {r['opencv_s'] * 1e3:.2f} | {r['ours_s'] * 1e3:.2f} | {r['per_pixel_s'] * 1e3:.2f} "
        f"| {r['ratio']:.1f}x | {r['per_pixel_ratio']:.1f}x | {r['cpu_ratio']:.1f}x "
        f"| {'met' if r['ratio'] <= TARGET_RATIO else 'missed'} |"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="640x480 scenes only, fewer rounds")
    p.add_argument("--threads", type=int, nargs="+", help="thread counts (default: 1, 2, all)")
    p.add_argument("--rounds", type=int, default=None, help="timing rounds (default 15)")
    p.add_argument("--scene-dir", type=Path, default=None, help="cache of rendered scenes")
    p.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = p.parse_args(argv)
    cores = os.cpu_count() or 1
    threads = args.threads or sorted({1, min(2, cores), cores})
    rounds = args.rounds or (7 if args.quick else 15)
    machine = (
        f"{platform.processor() or platform.machine()}, {cores} cores, load "
        f"{os.getloadavg()[0]:.1f}; {time.strftime('%Y-%m-%d %H:%M %Z')}; "
        f"OpenCV {cv2.__version__}, warp {wp.__version__}"
    )
    print(machine)
    print(HEADER, flush=True)
    rows = []
    for name, model, img in scenes(args.quick, args.scene_dir):
        rows += measure(name, model, img, threads, rounds)
    if args.json is not None:
        args.json.write_text(
            json.dumps({"machine": machine, "cores": cores, "rows": rows}, indent=1)
        )
    return 0 if all(r["identical"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
