"""Detections are bit-identical to the saved runs.

``tests/golden/detections_v0.npz`` was written by ``tests/golden/make_golden.py`` at commit
87d9450 (before the configuration and device-pipeline rework); it holds the scene images
and every run's keypoints. It predates the edge-response test (issue 16), so its
configurations run with ``edge=0``, the settings it was made with.
``tests/golden/detections_v1.npz`` (``tests/golden/make_golden_v1.py``, on v0's images)
holds the default with the edge test on, and a few variants of it. Scores, pixels, order, totals and truncation must match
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

GOLDEN = Path(__file__).parent / "golden"
#: file -> options every run of it adds (v0 was made before the edge test existed)
FILES = {"detections_v0.npz": {"edge": 0.0}, "detections_v1.npz": {}}
_DATA = {f: np.load(GOLDEN / f) for f in FILES}
_META = {f: json.loads(str(d["meta"])) for f, d in _DATA.items()}
CASES = [(f, s, c) for f, m in _META.items() for s in m["scenes"] for c in m["configs"]]


@pytest.fixture(scope="module")
def models():
    return {name: from_params(p) for name, p in _META["detections_v0.npz"]["scenes"].items()}


@pytest.mark.parametrize(
    ("file", "scene", "config"), CASES, ids=[f"{f[11:13]}-{s}-{c}" for f, s, c in CASES]
)
def test_detections_match_the_saved_run(file, scene, config, models, device):
    opts = {**FILES[file], **_META[file]["configs"][config]}
    data = _DATA[file]
    kps = SphereFast(models[scene], device=device, **opts).detect(data[f"{scene}/image"])
    key = f"{scene}/{config}"
    total, truncated = data[f"{key}/total"]
    assert (kps.total, kps.truncated) == (int(total), bool(truncated))
    np.testing.assert_array_equal(kps.pixels, data[f"{key}/pixels"])
    np.testing.assert_array_equal(kps.scores, data[f"{key}/scores"])
    if device == "cpu":
        np.testing.assert_array_equal(kps.xy, data[f"{key}/xy"])
    else:  # CUDA contracts the apex shift's multiply-add (FMA): at most 1 float32 ulp apart
        np.testing.assert_allclose(kps.xy, data[f"{key}/xy"], rtol=0, atol=1e-4)
    ref = data[f"{key}/bearings"].astype(np.float64)
    got = kps.bearings.astype(np.float64)
    angle = np.arctan2(np.linalg.norm(np.cross(ref, got), axis=1), (ref * got).sum(axis=1))
    assert angle.max(initial=0.0) <= 1e-5
