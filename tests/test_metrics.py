"""Evaluation metrics on hand-made cases with exactly known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spherefast_warp import EquidistantModel, ParameterError
from spherefast_warp.evaluation import metrics as mt
from spherefast_warp.evaluation import render as rd
from spherefast_warp.evaluation.scenes import polygon_planes


def _bearing(incidence_deg: float, azimuth_deg: float = 0.0) -> np.ndarray:
    t, a = np.deg2rad(incidence_deg), np.deg2rad(azimuth_deg)
    return np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])


def test_band_index_edges():
    deg = np.array([0.0, 29.999, 30.0, 60.0, 89.9, 90.0, 120.0, np.nan])
    np.testing.assert_array_equal(mt.band_index(np.deg2rad(deg)), [0, 0, 1, 2, 2, 3, 3, -1])


def test_greedy_match_is_one_to_one_and_breaks_ties_by_index():
    det = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 10.0]])
    gt = np.array([[0.5, 0.0], [10.0, 12.5], [20.0, 20.0]])
    ia, ib, d = mt.greedy_match(det, gt, 3.0)
    np.testing.assert_array_equal(ia, [0, 2])
    np.testing.assert_array_equal(ib, [0, 1])
    np.testing.assert_allclose(d, [0.5, 2.5])


def test_greedy_match_takes_the_closest_pair_first():
    # Greedy, not optimal: a1-b0 (0.9) is taken first, so a0 is left without a partner
    # (a0-b1 is 3.5 > 3). Hungarian matching would pair both.
    ia, ib, _ = mt.greedy_match(np.array([[0.0, 0], [2.0, 0]]), np.array([[1.1, 0], [3.5, 0]]), 3.0)
    np.testing.assert_array_equal(ia, [1])
    np.testing.assert_array_equal(ib, [0])


def test_greedy_match_angular_and_per_target_tolerance():
    a = np.array([_bearing(10.0), _bearing(50.0)])
    b = np.array([_bearing(10.5), _bearing(52.0)])
    ia, ib, d = mt.greedy_match(a, b, np.deg2rad([1.0, 1.0]), angular=True)
    np.testing.assert_array_equal(ia, [0])
    np.testing.assert_allclose(d, [np.deg2rad(0.5)], atol=1e-12)
    ia, _, _ = mt.greedy_match(a, b, np.deg2rad([1.0, 3.0]), angular=True)
    np.testing.assert_array_equal(ia, [0, 1])


def test_score_detections_exact_numbers():
    gt_xy = np.array([[10.0, 10.0], [50.0, 10.0], [90.0, 10.0], [130.0, 10.0]])
    gt_inc = np.deg2rad([10.0, 40.0, 70.0, 100.0])
    det_xy = np.array(
        [
            [11.0, 10.0],  # gt0 at 1.0 px                       band 0
            [52.5, 10.0],  # gt1 at 2.5 px: duplicate, loses     band 1 -> false positive
            [50.0, 11.5],  # gt1 at 1.5 px                       band 1
            [94.0, 10.0],  # gt2 at 4.0 px: only within its ring tolerance  band 2
            [130.0, 10.5],  # gt3 at 0.5 px                       band 3
            [70.0, 70.0],  # nothing, inside the region          band 1
            [70.0, 150.0],  # nothing, outside the region          band 1 (not counted)
            [30.0, 40.0],  # 1 px from a don't-care point         band 0 (not counted)
        ]
    )
    det_b = np.array([_bearing(x) for x in (10, 40, 40, 70, 100, 40, 40, 10)])
    region = np.zeros((120, 160), dtype=bool)
    region[:100] = True
    out = mt.score_detections(
        det_xy,
        det_b,
        gt_xy,
        gt_inc,
        tol_px=3.0,
        ring_tol_px=np.array([0.5, 5.0, 5.0, 5.0]),
        region_mask=region,
        dont_care_xy=np.array([[31.0, 40.0]]),
    )
    a = out["all"]
    assert (a.n_true, a.n_matched, a.n_detections) == (4, 3, 6)
    assert a.recall == 0.75 and a.recall_ring == 0.75
    assert a.precision == 3 / 6
    assert math.isclose(a.error_mean_px, 1.0) and math.isclose(a.error_median_px, 1.0)
    assert [out[n].recall for n in ("0-30", "30-60", "60-90", ">90")] == [1.0, 1.0, 0.0, 1.0]
    assert [out[n].recall_ring for n in ("0-30", "30-60", "60-90", ">90")] == [0, 1, 1, 1]
    assert out["30-60"].precision == 1 / 3  # gt1's match, its duplicate, the stray
    assert out["0-30"].n_detections == 1  # the don't-care detection is dropped
    assert out["60-90"].precision == 0.0
    assert math.isnan(out["60-90"].error_mean_px)


def test_score_detections_empty_inputs_give_nan():
    out = mt.score_detections(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0))
    assert math.isnan(out["all"].recall) and math.isnan(out["all"].precision)
    out = mt.score_detections(np.zeros((0, 2)), np.zeros((0, 3)), [[1.0, 1.0]], [0.1])
    assert out["all"].recall == 0.0 and out["0-30"].n_true == 1


def test_score_detections_errors():
    with pytest.raises(ParameterError, match="bearings"):
        mt.score_detections(np.zeros((2, 2)), np.zeros((1, 3)), np.zeros((0, 2)), np.zeros(0))
    with pytest.raises(ParameterError, match="tol_px"):
        mt.score_detections(
            np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0), tol_px=0.0
        )
    with pytest.raises(ParameterError, match="ring_tol_px"):
        mt.score_detections(
            np.zeros((0, 2)), np.zeros((0, 3)), [[1.0, 1.0]], [0.1], ring_tol_px=np.ones(2)
        )


def test_repeatability_under_a_pure_rotation():
    cam = EquidistantModel.from_fov(190.0, size_hw=(200, 200))
    r12 = rd.rotation_about((0.0, 1.0, 0.0), np.deg2rad(10.0))
    tol = np.deg2rad(0.5)
    b1 = np.array(
        [
            _bearing(5, 0),
            _bearing(10, 90),
            _bearing(15, 180),
            _bearing(20, 45),
            _bearing(25, 300),
            _bearing(93, 0),  # rotated to 103 degrees: outside view 2, not counted
        ]
    )
    b2 = b1[:5] @ r12.T
    b2[3] = rd.rotation_about((1.0, 0.0, 0.0), 2 * tol) @ b2[3]  # moved beyond tolerance
    b2 = np.concatenate([b2[[0, 1, 3]], [_bearing(40, 10), _bearing(50, 200)]])
    out = mt.repeatability(b1, b2, model1=cam, model2=cam, rotation_12=r12, tol_rad=tol)
    a = out["all"]
    assert (a.n1, a.n2, a.n_matched) == (5, 5, 2)
    assert a.repeatability == 2 / 5
    assert (out["0-30"].n1, out["0-30"].n_matched) == (5, 2)
    assert math.isnan(out[">90"].repeatability)


def test_repeatability_of_rendered_ground_truth_is_one():
    cam = EquidistantModel.from_fov(150.0, size_hw=(120, 120))
    scene = polygon_planes(seed=2)
    first = rd.render(cam, scene, supersample=1)
    r12 = rd.rotation_about((0.2, 1.0, 0.0), np.deg2rad(20.0))
    second = rd.rotated_view(first, cam, scene, r12, supersample=1)
    v1, v2 = first.corners_visible, second.corners_visible
    out = mt.repeatability(
        first.corners_bearing[v1],
        second.corners_bearing[v2],
        model1=cam,
        model2=cam,
        rotation_12=r12,
        tol_rad=1e-6,
    )
    assert out["all"].n_matched > 10
    assert out["all"].repeatability == 1.0
    # The same with the motion given as mapped bearings (the translation path).
    out2 = mt.repeatability(
        first.corners_bearing[v1],
        second.corners_bearing[v2],
        model1=cam,
        model2=cam,
        tol_rad=1e-6,
        bearings1_in_2=first.corners_bearing[v1] @ r12.T,
        bearings2_in_1=second.corners_bearing[v2] @ r12,
    )
    assert out2["all"] == out["all"]


def test_repeatability_errors():
    cam = EquidistantModel.from_fov(90.0, size_hw=(32, 32))
    with pytest.raises(ParameterError, match="rotation_12"):
        mt.repeatability(np.zeros((0, 3)), np.zeros((0, 3)), model1=cam, model2=cam, tol_rad=0.1)
    with pytest.raises(ParameterError, match="tol_rad"):
        mt.repeatability(
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            model1=cam,
            model2=cam,
            tol_rad=0.0,
            rotation_12=np.eye(3),
        )


def test_top_k_orders_by_score_then_position():
    xy = np.array([[5.0, 1.0], [1.0, 1.0], [0.0, 0.0], [3.0, 2.0]])
    scores = np.array([2.0, 2.0, 1.0, 9.0])
    np.testing.assert_array_equal(mt.top_k(xy, scores, 3), [3, 1, 0])
    np.testing.assert_array_equal(mt.top_k(xy, scores, 10), [3, 1, 0, 2])
    assert mt.top_k(xy, scores, 0).size == 0
    with pytest.raises(ParameterError, match="k must be"):
        mt.top_k(xy, scores, -1)
    with pytest.raises(ParameterError, match="scores"):
        mt.top_k(xy, scores[:2], 1)
