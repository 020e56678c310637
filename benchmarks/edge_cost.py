"""What the edge-response test costs: the default detector with ``edge=0`` against its default,
in the same run, on the same frames (interleaved, so a busy machine slows both alike).

    python benchmarks/edge_cost.py                 # CPU, 640x480, fast9 and fast12
    python benchmarks/edge_cost.py --device cuda:0 --sizes 640x480 2048x2048

Prints, per size and arc length, the median ``detect`` time of both, their ratio and the
keypoint counts (the test runs on the 3x3-NMS survivors only).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spherefast_warp import EquidistantModel, SphereFast  # noqa: E402
from spherefast_warp.bench import machine, synthetic_scene  # noqa: E402
from spherefast_warp.device import resolve_device  # noqa: E402


def interleaved(det: SphereFast, img: np.ndarray, variants: dict, repeat: int) -> dict:
    """Median seconds per variant (per-call overrides), the variants run in turn."""
    for kw in variants.values():
        for _ in range(3):
            det.detect(img, **kw)
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(repeat):
        for name, kw in variants.items():
            t0 = time.perf_counter()
            det.detect(img, **kw)
            times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(t)) for name, t in times.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--sizes", nargs="*", default=["640x480"], help="WxH")
    p.add_argument("--repeat", type=int, default=100)
    a = p.parse_args(argv)
    device = resolve_device(a.device)
    print(machine(device))
    for size in a.sizes:
        w, h = (int(v) for v in size.split("x"))
        model = EquidistantModel.from_fov(190.0, size_hw=(h, w))
        img = synthetic_scene((h, w), None)
        for n in (9, 12):
            det = SphereFast(model, n=n, device=device)
            edge = det.config.resolved().edge
            t = interleaved(det, img, {"off": {"edge": 0.0}, "on": {}}, a.repeat)
            k0, k1 = len(det.detect(img, edge=0.0)), len(det.detect(img))
            print(
                f"{size} fast{n}: detect edge=0 {t['off'] * 1e3:.3f} ms, edge={edge} "
                f"{t['on'] * 1e3:.3f} ms, ratio {t['on'] / t['off']:.3f}; "
                f"keypoints {k0} -> {k1}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
