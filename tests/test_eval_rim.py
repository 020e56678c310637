"""The evaluation's rim run: rim false positives, detection masks, the rim and ablation tables."""

from __future__ import annotations

import io

import numpy as np
import pytest

from spherefast_warp import EquidistantModel
from spherefast_warp.evaluation.cases import Case
from spherefast_warp.evaluation.cli import ABLATION_DETECTORS
from spherefast_warp.evaluation.detectors import Detections, DetectorSpec
from spherefast_warp.evaluation.report import ablation_table, rim_table
from spherefast_warp.evaluation.suite import (
    RIM_PX,
    RIM_WIDE_PX,
    SuiteConfig,
    _rim_counts,
    aggregate,
    run_suite,
)
from spherefast_warp.valid_region import border_distance


def _case(area: np.ndarray, gt_xy: np.ndarray) -> Case:
    h, w = area.shape
    lens = EquidistantModel.from_fov(190.0, (h, w))
    return Case(
        name="c",
        lens="l",
        lens_class="ideal-190",
        source="s",
        model=lens,
        image=np.zeros((h, w), np.uint8),
        gt_xy=gt_xy,
        gt_incidence=np.zeros(len(gt_xy)),
        region=area,
        outer=area,
        dont_care_xy=np.zeros((0, 2)),
        border_area=area,
    )


def test_rim_false_positives_are_unmatched_detections_at_or_beyond_the_border():
    area = np.zeros((60, 80), bool)
    area[:, :40] = True  # the border runs between columns 39 and 40
    xy = np.array(
        [
            [38.0, 30.0],  # 2 px inside: a rim false positive
            [37.0, 10.0],  # 3 px inside, but a true corner: not counted
            [50.0, 30.0],  # outside the area: counted
            [33.0, 30.0],  # 7 px inside: only within the wide zone
            [10.0, 30.0],  # deep inside: not counted
        ]
    )
    dets = Detections(xy, np.tile([0.0, 0.0, 1.0], (5, 1)), np.arange(5.0)[::-1])
    case = _case(area, gt_xy=np.array([[37.5, 10.0]]))
    assert RIM_PX < 7.0 <= RIM_WIDE_PX
    assert _rim_counts(case, dets, border_distance(area)) == (2, 3)
    assert _rim_counts(case, dets, None) == (0, 0)


def test_an_unknown_mask_kind_is_refused():
    with pytest.raises(ValueError, match="mask must be one of"):
        DetectorSpec("x", "default", mask="circle")


@pytest.fixture(scope="module")
def rim_run():
    specs = [
        s
        for s in ABLATION_DETECTORS
        if s.name in ("opencv", "default", "default+calibration", "default+auto")
    ]
    config = SuiteConfig(
        quick=True,
        arcs=(9,),
        size=240,
        real=False,
        scenes=("polygons",),
        lenses=("ideal-190",),
        borders=True,
    )
    rows, _ = run_suite(specs, config, progress=io.StringIO())
    return [s.name for s in specs], rows


def test_the_masks_remove_rim_false_positives_without_losing_corners(rim_run):
    names, rows = rim_run
    agg = {(a["detector"], a["budget"], a["band"]): a for a in aggregate(rows)}
    every = {d: agg[(d, "all", "all")] for d in names}
    assert all(a["n_images"] == 1 for a in every.values())
    # planar FAST fires along the black border of the ideal lens's image circle
    assert every["opencv"]["rim_per_image"] >= 3
    for masked in ("default+calibration", "default+auto"):
        assert every[masked]["rim_per_image"] == 0
        assert every[masked]["recall3"] >= every["default"]["recall3"] - 0.02
    # the rim counts live in the "all" band only
    assert all(r["n_rim"] == 0 for r in rows if r["band"] != "all")


def test_the_rim_and_ablation_tables_list_every_group_and_detector(rim_run):
    names, rows = rim_run
    table = rim_table(aggregate(rows), aggregate(rows, by="source"))
    assert table.count("\n") == 3  # header, rule, the one lens class
    assert table.splitlines()[2].startswith("| ideal-190 | synthetic | 1 |")
    ablation = ablation_table(aggregate(rows, by="data"), names)
    for name in names:
        assert f"| {name} |" in ablation
