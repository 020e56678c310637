"""Write ``detections_v1.npz``: detections of the default detector with its edge-response test.

Why a second file: ``detections_v0.npz`` holds the detector as it was before the edge test
(issue 16) and stays the check of those settings (``tests/test_golden.py`` runs its
configurations with ``edge=0``). The edge test changes the default's detections, so the
default settings get this file. It reuses v0's scene images (so neither file depends on
the renderer) and runs the configurations of :data:`CONFIGS` on each, with the public
``SphereFast(model, **options).detect(image)`` API on the CPU::

    python tests/golden/make_golden_v1.py

Rerun it only when a change of the detections is intended, and say why in the commit.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from spherefast_warp import SphereFast  # noqa: E402
from spherefast_warp.camera import from_params  # noqa: E402
from spherefast_warp.config import DEFAULT_EDGE  # noqa: E402

#: (name, options) of the runs with the edge test on; each runs on every v0 scene.
CONFIGS = [
    ("default", {}),
    ("fast12", {"n": 12}),
    ("t35", {"threshold": 35}),
    ("edge_strict", {"edge": 0.3}),
    ("top100", {"max_keypoints": 100}),
]


def main() -> None:
    v0 = np.load(HERE / "detections_v0.npz")
    scenes = json.loads(str(v0["meta"]))["scenes"]
    out: dict[str, np.ndarray] = {}
    meta = {"configs": dict(CONFIGS), "scenes": scenes, "default_edge": DEFAULT_EDGE}
    for sname, params in scenes.items():
        model, image = from_params(params), v0[f"{sname}/image"]
        out[f"{sname}/image"] = image
        for cname, opts in CONFIGS:
            kps = SphereFast(model, device="cpu", **opts).detect(image)
            key = f"{sname}/{cname}"
            out[f"{key}/xy"] = kps.xy
            out[f"{key}/scores"] = kps.scores
            out[f"{key}/pixels"] = kps.pixels
            out[f"{key}/bearings"] = kps.bearings
            out[f"{key}/total"] = np.array([kps.total, int(kps.truncated)])
            off = SphereFast(model, device="cpu", **{**opts, "edge": 0.0}).detect(image).total
            print(f"{key}: {len(kps)} keypoints (total {kps.total}; {off} with edge=0)")
    out["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(HERE / "detections_v1.npz", **out)


if __name__ == "__main__":
    main()
