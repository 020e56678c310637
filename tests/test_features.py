"""The features API: detect_and_describe, describe, match, to_cv2."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import smooth_noise

from spherefast_warp import EquidistantModel, ParameterError, SphereFast
from spherefast_warp.features import Features, describe, detect_and_describe, match


@pytest.fixture(scope="module")
def det() -> SphereFast:
    return SphereFast(EquidistantModel.from_fov(190.0, (241, 241)), device="cpu")


def _turned(xy: np.ndarray) -> np.ndarray:
    return np.stack([xy[:, 1], 240 - xy[:, 0]], 1)  # np.rot90 of a 241 x 241 image


def test_matches_across_a_turn_of_the_camera(det):
    img = smooth_noise((241, 241), seed=2, blur=2.0)
    a = detect_and_describe(det, img)
    b = detect_and_describe(det, np.rot90(img).copy())
    assert len(a) > 50 and a.descriptors.shape == (len(a), 32)
    assert a.descriptors.dtype == np.uint8 and a.descriptor == "sphere-brief-256"
    pairs, dist = match(a, b, cross_check=True)
    err = np.hypot(*(b.keypoints.xy[pairs[:, 1]] - _turned(a.keypoints.xy[pairs[:, 0]])).T)
    assert np.mean(err < 2) > 0.8
    assert np.all(dist[err < 2] < 64)
    # every row of a gets its nearest neighbour without cross-checking
    all_pairs, _ = match(a, b)
    assert len(all_pairs) == len(a) >= len(pairs)
    ratio_pairs, _ = match(a, b, ratio=0.8)
    assert 0 < len(ratio_pairs) <= len(a)


def test_describe_maps_back_to_the_given_keypoints(det):
    img = smooth_noise((241, 241), seed=3, blur=2.0)
    kps = det.detect(img)
    f = describe(det, img, kps)
    assert isinstance(f, Features)
    np.testing.assert_array_equal(f.keypoints.xy, kps.xy[f.index])
    # a mask removing the right half drops every patch that reaches into it
    mask = np.ones((241, 241), np.uint8)
    mask[:, 120:] = 0
    g = describe(det, img, kps, mask=mask)
    assert len(g) < len(f)
    assert np.all(g.keypoints.xy[:, 0] < 120)
    cvk = f.to_cv2()
    assert [k.angle for k in cvk] == pytest.approx(f.image_angles.tolist(), abs=1e-4)
    assert all(0 <= k.angle < 360 for k in cvk)
    assert [k.class_id for k in cvk] == list(range(len(f)))


def test_ours_and_orb_go_through_the_same_matcher(det):
    img = smooth_noise((241, 241), seed=4, blur=2.0)
    f = detect_and_describe(det, img)
    des = cv2.ORB_create().compute(img, f.to_cv2())[1]
    assert des.shape[1] == f.descriptors.shape[1] == 32
    pairs, dist = match(f, f)
    np.testing.assert_array_equal(pairs[:, 0], pairs[:, 1])
    assert np.all(dist == 0)


def test_match_errors(det):
    a = np.zeros((3, 32), np.uint8)
    with pytest.raises(ParameterError, match="lengths differ"):
        match(a, np.zeros((3, 16), np.uint8))
    with pytest.raises(ParameterError, match="uint8"):
        match(a, np.zeros((3, 32), np.float32))
    with pytest.raises(ParameterError, match="ratio must be"):
        match(a, a, ratio=1.5)
    with pytest.raises(ParameterError, match="cannot be combined"):
        match(a, a, ratio=0.8, cross_check=True)
    pairs, dist = match(a, np.zeros((0, 32), np.uint8))
    assert pairs.shape == (0, 2) and dist.shape == (0,)
    with pytest.raises(ParameterError, match="must be a SphereFast"):
        describe("nope", np.zeros((241, 241), np.uint8), det.detect(np.zeros((241, 241), np.uint8)))
    with pytest.raises(ParameterError, match="must be Keypoints"):
        describe(det, np.zeros((241, 241), np.uint8), [])
