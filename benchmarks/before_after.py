"""CPU detect of two checkouts on the same scenes, each as a ratio to OpenCV in its own run.

    git worktree add /tmp/before 87d9450      # the detector before the device pipeline
    python benchmarks/before_after.py /tmp/before .

Each checkout runs in its own process (alternating, ``--rounds`` times), times the default
fast9 and fast12 detectors and OpenCV's FAST-9 on the golden scenes
(tests/golden/detections_v0.npz: a 640x480 room through a 190-degree lens, a 400x400
Kannala-Brandt scene, 640x480 noise through a real OCamCalib lens), and reports the median
time and the ratio to OpenCV measured in the same process, so a loaded machine shifts both.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
GOLDEN = HERE.parent / "tests" / "golden" / "detections_v0.npz"

_CHILD = r"""
import json, sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
import cv2
from spherefast_warp import SphereFast
from spherefast_warp.camera import from_params
data = np.load(sys.argv[2])
meta = json.loads(str(data["meta"]))
out = {}
fd = cv2.FastFeatureDetector.create(20, True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)
for scene, params in meta["scenes"].items():
    model, img = from_params(params), data[scene + "/image"]
    for name, opts in (("fast9", {}), ("fast12", {"n": 12})):
        det = SphereFast(model, device="cpu", **opts)
        for _ in range(3):
            det.detect(img)
        ours, ocv = [], []
        for _ in range(int(sys.argv[3])):
            t0 = time.perf_counter(); det.detect(img); ours.append(time.perf_counter() - t0)
            t0 = time.perf_counter(); fd.detect(img); ocv.append(time.perf_counter() - t0)
        out[f"{scene} {name}"] = [float(np.median(ours)), float(np.median(ocv))]
print(json.dumps(out))
"""


def run(checkout: Path, repeat: int) -> dict[str, list[float]]:
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(checkout.resolve()), str(GOLDEN), str(repeat)],
        capture_output=True,
        text=True,
        check=True,
        cwd="/",
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("before", type=Path, help="checkout of the older version")
    p.add_argument("after", type=Path, help="checkout of the newer version")
    p.add_argument("--rounds", type=int, default=3, help="alternating runs of each")
    p.add_argument("--repeat", type=int, default=20, help="timed detections per figure")
    a = p.parse_args(argv)
    results: dict[str, dict[str, list[list[float]]]] = {"before": {}, "after": {}}
    for r in range(a.rounds):
        print(f"round {r + 1} of {a.rounds} ...", flush=True)
        for label, path in (("before", a.before), ("after", a.after)):
            for key, value in run(path, a.repeat).items():
                results[label].setdefault(key, []).append(value)
    print("| scene, detector | before ms | before / OpenCV | after ms | after / OpenCV |")
    print("|---|---|---|---|---|")
    for key in results["after"]:
        cells = []
        for label in ("before", "after"):
            runs = np.array(results[label][key])
            cells += [
                f"{np.median(runs[:, 0]) * 1e3:.2f}",
                f"{np.median(runs[:, 0] / runs[:, 1]):.1f}x",
            ]
        print(f"| {key} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
