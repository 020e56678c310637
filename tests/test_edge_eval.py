"""The edge-response test in the evaluation: the aliased condition and the no-edge row."""

from __future__ import annotations

import io

import numpy as np

from spherefast_warp.evaluation.cli import ABLATION_DETECTORS, FULL_DETECTORS, QUICK_DETECTORS
from spherefast_warp.evaluation.detectors import DetectorSpec
from spherefast_warp.evaluation.suite import SuiteConfig, aggregate, run_suite


def test_every_run_compares_the_default_with_and_without_the_edge_test():
    for specs, off in (
        (QUICK_DETECTORS, "no-edge"),
        (FULL_DETECTORS, "no-edge"),
        (ABLATION_DETECTORS, "no-edge+auto"),
    ):
        spec = {s.name: s for s in specs}[off]
        assert spec.ring == "default" and dict(spec.overrides) == {"edge": 0.0}
    # the report's own rings run as specified, without the test
    assert DetectorSpec("constant", "constant").edge == 0.0


def test_on_aliased_renders_the_edge_test_raises_precision_and_keeps_recall():
    specs = (
        DetectorSpec("opencv", None),
        DetectorSpec("no-edge", "default", overrides=(("edge", 0.0),)),
        DetectorSpec("default", "default"),
    )
    runs = {}
    for supersample in (1, 4):
        config = SuiteConfig(
            quick=True,
            arcs=(9,),
            size=320,
            real=False,
            scenes=("checkerboard",),
            lenses=("ideal-190",),
            supersample=supersample,
        )
        rows, _ = run_suite(specs, config, progress=io.StringIO())
        runs[supersample] = {
            a["detector"]: a for a in aggregate(rows) if a["budget"] == "all" and a["band"] == "all"
        }
    aliased, smooth = runs[1], runs[4]
    # aliasing makes edge responses: without the test, precision falls on the aliased render
    assert aliased["no-edge"]["precision"] < smooth["no-edge"]["precision"]
    assert aliased["default"]["precision"] > aliased["no-edge"]["precision"] + 0.015
    for run in (aliased, smooth):
        assert run["default"]["recall3"] >= run["no-edge"]["recall3"] - 0.01
        assert np.isfinite(run["default"]["precision"])
