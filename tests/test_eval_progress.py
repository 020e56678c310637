"""The evaluation counts its cases before rendering them: progress says "i of N" and the time left."""

from __future__ import annotations

import io
import re

import pytest

from spherefast_warp.evaluation.cases import real_cases, synthetic_cases
from spherefast_warp.evaluation.cli import ABLATION_DETECTORS
from spherefast_warp.evaluation.datasets import shared_datasets_dir
from spherefast_warp.evaluation.suite import SuiteConfig, _eta, run_suite


def test_the_synthetic_count_is_known_before_rendering_and_matches_what_is_rendered():
    cases = synthetic_cases(
        quick=True, size=96, scenes=("polygons", "checkerboard"), lenses=("ideal-190",)
    )
    n = len(cases)  # nothing rendered yet
    names = [c.name for c in cases]
    assert n == len(names) >= 2
    assert len(set(names)) == n
    # iterating twice renders the same cases again (a plan, not a spent generator)
    assert [c.name for c in cases] == names


@pytest.mark.skipif(shared_datasets_dir() is None, reason="needs ../shared/datasets")
@pytest.mark.parametrize("borders", [False, True])
def test_the_real_count_matches_what_is_read(borders):
    cases = real_cases(quick=True, borders=borders)
    assert len(cases) == sum(1 for _ in cases) > 0


def test_the_time_left_is_the_mean_pace_times_the_cases_left():
    assert _eta(30.0, 3, 9) == "1:00"
    assert _eta(10.0, 4, 4) == "0:00"
    assert _eta(125.0, 1, 2) == "2:05"


def test_each_progress_line_says_i_of_n_and_the_time_left():
    specs = [s for s in ABLATION_DETECTORS if s.name == "opencv"]
    config = SuiteConfig(
        quick=True,
        arcs=(9,),
        size=96,
        real=False,
        scenes=("polygons", "checkerboard"),
        lenses=("ideal-190",),
    )
    out = io.StringIO()
    run_suite(specs, config, progress=out)
    lines = out.getvalue().splitlines()
    total = len(lines)
    assert total >= 2
    for i, line in enumerate(lines, 1):
        assert re.match(rf"\[eval\]\s+{i} of {total} \S+\s+\d+\.\d s, \d+:\d\d left$", line), line
    assert lines[-1].endswith("0:00 left")


def _agg(data: str, rep: float) -> list[dict]:
    return [
        {
            "data": data,
            "lens_class": "fisheye",
            "detector": "default",
            "n": 9,
            "t": 25,
            "budget": "all",
            "band": band,
            "recall3": 0.9,
            "precision": 0.8,
            "repeatability": rep,
        }
        for band in ("0-30", "30-60", "60-90", ">90")
    ]


@pytest.mark.parametrize("rep", [float("nan"), 0.7])
def test_no_band_plot_panel_is_left_empty(tmp_path, rep):
    pytest.importorskip("matplotlib")
    import cv2
    import numpy as np

    from spherefast_warp.evaluation.report import plots

    (path,) = plots(_agg("real", rep), ["default"], tmp_path)
    bgr = cv2.imread(str(path))
    red = np.abs(bgr.astype(int) - (40, 39, 214)).sum(axis=2) < 60  # tab:red, BGR
    half = bgr.shape[1] // 2
    # the default's curve is drawn in both panels: recall, then repeatability or precision
    assert red[:, :half].sum() > 200
    assert red[:, half:].sum() > 200
