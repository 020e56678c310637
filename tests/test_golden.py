"""Detections are bit-identical to the saved run of the pre-refactor detector.

``tests/golden/detections_v0.npz`` was written by ``tests/golden/make_golden.py`` at commit
87d9450 (before the configuration and device-pipeline rework); it holds the scene images
and every run's keypoints. Scores, pixels, order, totals and truncation must match
exactly on every device, positions exactly on the CPU (the saved run's device) and within
1e-4 px on CUDA (its compiler fuses the apex shift's multiply-add: 1 float32 ulp, measured
on an H200); bearings within 1e-5 rad (they may now come from a float32 unprojection on
the device).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from spherefast_warp import SphereFast
from spherefast_warp.camera import from_params

GOLDEN = Path(__file__).parent / "golden" / "detections_v0.npz"
_DATA = np.load(GOLDEN)
_META = json.loads(str(_DATA["meta"]))
CASES = [(s, c) for s in _META["scenes"] for c in _META["configs"]]


@pytest.fixture(scope="module")
def models():
    return {name: from_params(p) for name, p in _META["scenes"].items()}


@pytest.mark.parametrize(("scene", "config"), CASES, ids=[f"{s}-{c}" for s, c in CASES])
def test_detections_match_the_saved_run(scene, config, models, device):
    opts = _META["configs"][config]
    kps = SphereFast(models[scene], device=device, **opts).detect(_DATA[f"{scene}/image"])
    key = f"{scene}/{config}"
    total, truncated = _DATA[f"{key}/total"]
    assert (kps.total, kps.truncated) == (int(total), bool(truncated))
    np.testing.assert_array_equal(kps.pixels, _DATA[f"{key}/pixels"])
    np.testing.assert_array_equal(kps.scores, _DATA[f"{key}/scores"])
    if device == "cpu":
        np.testing.assert_array_equal(kps.xy, _DATA[f"{key}/xy"])
    else:  # CUDA contracts the apex shift's multiply-add (FMA): at most 1 float32 ulp apart
        np.testing.assert_allclose(kps.xy, _DATA[f"{key}/xy"], rtol=0, atol=1e-4)
    ref = _DATA[f"{key}/bearings"].astype(np.float64)
    got = kps.bearings.astype(np.float64)
    angle = np.arctan2(np.linalg.norm(np.cross(ref, got), axis=1), (ref * got).sum(axis=1))
    assert angle.max(initial=0.0) <= 1e-5
