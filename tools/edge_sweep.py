"""Sweep the edge-response ratio: the default detector at several ``edge`` values on the
evaluation's quick cases (docs/evaluation.md, "Edge-response rejection").

    SPHEREFAST_DATASETS=../shared/datasets python tools/edge_sweep.py
    SPHEREFAST_DATASETS=../shared/datasets python tools/edge_sweep.py --aliased

Prints R3 (all bands) / precision / detections per data kind, lens class (and "all"
pooled) and arc length, t = 25, with the same scoring as ``spherefast eval`` (3 px, corners whose
neighbourhood spans more than t grey levels, don't-care room edges).
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spherefast_warp import DetectorConfig, SphereFast  # noqa: E402
from spherefast_warp.evaluation.cases import real_cases, synthetic_cases  # noqa: E402
from spherefast_warp.evaluation.metrics import score_detections  # noqa: E402

EDGES = (0.0, 0.02, 0.05, 0.1, 0.2, 0.3)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--aliased", action="store_true", help="synthetic renders, 1 ray per pixel")
    p.add_argument("--threshold", type=int, default=25)
    a = p.parse_args(argv)
    sources = [
        ("synthetic", synthetic_cases(quick=True, size=480, supersample=1 if a.aliased else 4))
    ]
    if not a.aliased:
        sources.append(("real", real_cases(quick=True)))
    pooled: dict[tuple, list[int]] = defaultdict(lambda: [0, 0, 0, 0])
    for data, cases in sources:
        for case in cases:
            scored = case.detectable(a.threshold)
            for n in (9, 12):
                config = DetectorConfig(threshold=a.threshold, n=n, max_keypoints=1_000_000)
                det = SphereFast(case.model, config, mask=case.mask, device="cpu")
                for edge in EDGES:
                    k = det.detect(case.image, edge=edge)
                    r = score_detections(
                        k.xy.astype(np.float64),
                        k.bearings.astype(np.float64),
                        scored.gt_xy,
                        scored.gt_incidence,
                        tol_px=3.0,
                        ring_tol_px=np.full(len(scored.gt_xy), 3.0),
                        region_mask=scored.region,
                        dont_care_xy=scored.dont_care_xy,
                    )["all"]
                    ok = 0 if np.isnan(r.precision) else round(r.precision * r.n_detections)
                    for group in ("all", case.lens_class):
                        acc = pooled[(data, group, n, edge)]
                        for i, v in enumerate((r.n_true, r.n_matched, r.n_detections, ok)):
                            acc[i] += v
            print(f"[sweep] {case.name}", file=sys.stderr, flush=True)
    for (data, group, n, edge), (n_true, matched, dets, ok) in sorted(pooled.items()):
        print(
            f"{data} {group} fast{n} edge={edge}: R3 {matched / max(n_true, 1):.3f} "
            f"P {ok / max(dets, 1):.3f} detections {dets}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
