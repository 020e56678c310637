"""The scale pyramid: scaled camera models, level-0 exactness, cross-scale suppression."""

from __future__ import annotations

import glob
import warnings

import cv2
import numpy as np
import pytest
from conftest import SHARED, smooth_noise

from spherefast_warp import EquidistantModel, SphereFast
from spherefast_warp.camera import (
    DoubleSphereModel,
    EUCMModel,
    KannalaBrandtModel,
    PinholeRadtanModel,
    UnifiedModel,
    load,
)
from spherefast_warp.errors import CalibrationError, CalibrationWarning, ParameterError
from spherefast_warp.evaluation.render import render
from spherefast_warp.evaluation.scenes import checkerboard_room
from spherefast_warp.keypoints import Keypoints
from spherefast_warp.pyramid import SphereFastPyramid


def _models() -> list:
    size = (240, 320)
    out = [
        EquidistantModel.from_fov(190.0, size),
        KannalaBrandtModel(150, 150, 159.5, 119.5, (0.02, -0.004, 0, 0), size),
        UnifiedModel(150, 150, 159.5, 119.5, 0.9, size),
        DoubleSphereModel(125, 125, 159.5, 119.5, -0.2, 0.6, size),
        EUCMModel(125, 125, 159.5, 119.5, 0.6, 1.1, size),
        PinholeRadtanModel(200, 210, 159.5, 119.5, (0.01, -0.002, 1e-4, 0, 0), size, skew=0.3),
    ]
    if SHARED is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CalibrationWarning)
            out += [load(f) for f in sorted(glob.glob(str(SHARED / "*/calib_results*.txt")))[:2]]
    return out


@pytest.mark.parametrize("model", _models(), ids=lambda m: type(m).__name__)
@pytest.mark.parametrize("factor", [0.5, 0.37, 2.0])
def test_scaled_model_round_trips_against_the_unscaled(model, factor) -> None:
    scaled = model.scaled(factor)
    h, w = model.size_hw
    assert scaled.size_hw == (round(h * factor), round(w * factor))
    assert type(scaled) is type(model)
    rng = np.random.default_rng(0)
    xy = np.stack([rng.uniform(0, w - 1, 3000), rng.uniform(0, h - 1, 3000)], axis=1)
    b, ok = model.unproject(xy)
    xy_s = (xy + 0.5) * factor - 0.5
    b_s, ok_s = scaled.unproject(xy_s)
    assert ok.sum() > 1000
    np.testing.assert_array_equal(ok, ok_s)
    np.testing.assert_allclose(b_s[ok], b[ok], atol=1e-12)
    p, okp = scaled.project(b[ok])
    assert okp.all()
    np.testing.assert_allclose(p, xy_s[ok], atol=1e-6)


def test_scaled_matches_what_cv2_resize_does() -> None:
    """A pixel at (x + 0.5) f - 0.5: cv2.resize with fx = fy = f (no dsize) maps so."""
    img = np.zeros((240, 320), np.uint8)
    img[100:140, 150:170] = 255
    model = EquidistantModel.from_fov(190.0, img.shape)
    small = cv2.resize(img, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    assert small.shape == model.scaled(0.5).size_hw
    ys, xs = np.nonzero(small > 127)
    centre = np.array([xs.mean(), ys.mean()])
    np.testing.assert_allclose(centre, (np.array([159.5, 119.5]) + 0.5) * 0.5 - 0.5)


def test_scaled_errors() -> None:
    model = EquidistantModel.from_fov(190.0, (240, 320))
    with pytest.raises(CalibrationError, match="factor"):
        model.scaled(0.0)
    with pytest.raises(CalibrationError, match="factor"):
        model.scaled(float("nan"))
    with pytest.raises(CalibrationError, match="no pixel"):
        model.scaled(1e-4)


@pytest.fixture(scope="module")
def lens() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, size_hw=(160, 200), margin_px=2.0)


def test_one_level_is_exactly_the_detector(lens, device) -> None:
    img = smooth_noise(lens.size_hw, 1, blur=1.5)
    got = SphereFastPyramid(lens, levels=1, threshold=12, device=device).detect(img)
    ref = SphereFast(lens, threshold=12, device=device).detect(img)
    for name in ("xy", "bearings", "scores", "pixels"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name))
    np.testing.assert_array_equal(got.scales, np.ones(len(ref), np.float32))


def test_each_level_is_the_detector_on_the_resized_image(lens, device) -> None:
    img = smooth_noise(lens.size_hw, 2, blur=2.0)
    pyr = SphereFastPyramid(lens, levels=3, scale_factor=1.5, threshold=10, device=device)
    got = pyr.detect(img, max_keypoints=5000)
    budgets = pyr.budgets(5000)
    assert sum(budgets) == 5000 and budgets[0] > budgets[1] > budgets[2]
    assert set(np.unique(got.scales).tolist()) == {1.0, 1.5, 2.25}
    for level, s in enumerate(pyr.scales):
        model = lens if level == 0 else lens.scaled(1 / s)
        small = (
            img
            if level == 0
            else cv2.resize(img, None, fx=1 / s, fy=1 / s, interpolation=cv2.INTER_AREA)
        )
        ref = SphereFast(model, threshold=10, device=device).detect(
            small, max_keypoints=budgets[level]
        )
        mine = got.scales == np.float32(s)
        ref_xy = ((ref.xy + 0.5) * s - 0.5).astype(np.float32)
        # the pyramid keeps a subset of each level's keypoints, mapped to full resolution
        ref_rows = {tuple(r) for r in np.concatenate([ref_xy, ref.bearings], 1).tolist()}
        got_rows = [
            tuple(r) for r in np.concatenate([got.xy[mine], got.bearings[mine]], 1).tolist()
        ]
        assert got_rows and set(got_rows) <= ref_rows
    # the full-resolution bearing of each mapped position is the level's bearing
    b = lens.unproject(got.xy.astype(np.float64))[0]
    np.testing.assert_allclose(got.bearings, b, atol=2e-5)


def test_cross_scale_suppression(lens, device) -> None:
    img = smooth_noise(lens.size_hw, 3, blur=2.0)
    common = {"levels": 2, "threshold": 10, "device": device}
    off = SphereFastPyramid(lens, nms_radius=0.0, **common).detect(img)
    on = SphereFastPyramid(lens, nms_radius=2.0, **common).detect(img)
    assert len(on) < len(off) and on.total == len(on)
    assert (np.diff(on.scores) <= 0).all()
    rows_off = {tuple(r) for r in off.xy.tolist()}
    assert {tuple(r) for r in on.xy.tolist()} <= rows_off
    # no kept pair of different levels is closer than the radius (2 px of the coarse
    # level = 4 full-resolution pixels, as an angle at the keypoint)
    b0 = lens.unproject(on.xy)[0]
    ifov = np.min(
        [
            np.arccos(np.clip(np.sum(lens.unproject(on.xy + d)[0] * b0, 1), -1, 1))
            for d in np.eye(2)
        ],
        axis=0,
    )
    coarse, fine = on.scales == 2.0, on.scales == 1.0
    cos = on.bearings[fine].astype(float) @ on.bearings[coarse].astype(float).T
    angle = np.arccos(np.clip(cos, -1, 1))
    assert (angle >= 4.0 * ifov[fine][:, None] * 0.999).all()
    # every dropped keypoint has a better one of the other level within the radius
    kept = {tuple(r) for r in on.xy.tolist()}
    dropped = np.array([tuple(r) not in kept for r in off.xy.tolist()])
    assert dropped.any()
    for i in np.flatnonzero(dropped)[:50]:
        other = (off.scales != off.scales[i]) & (off.scores >= off.scores[i])
        near = np.arccos(np.clip(off.bearings[other].astype(float) @ off.bearings[i], -1, 1))
        assert near.min() < 4.0 * 1.02 / lens.f  # 4 px: equidistant ifov is 1 / f


def test_a_scene_at_two_zooms(device) -> None:
    """The coarse level of a 2x zoom finds what the 1x view finds (same scene, pose)."""
    size = (240, 240)
    f1 = 60.0
    c = (119.5, 119.5)
    wide = EquidistantModel(f1, c, size, 2 * np.degrees(110 / f1))
    zoom = EquidistantModel(2 * f1, c, size, 2 * np.degrees(110 / (2 * f1)))
    scene = checkerboard_room(seed=3)
    opts = {"translation": scene.camera_position, "supersample": 4, "blur_sigma": 0.7}
    img1 = render(wide, scene, **opts).image
    img2 = render(zoom, scene, **opts).image
    one = SphereFast(wide, threshold=20, device=device).detect(img1)
    pyr = SphereFastPyramid(zoom, levels=2, scale_factor=2.0, threshold=20, device=device)
    two = pyr.detect(img2)
    # the 1x view's keypoints inside the zoom's view (a 2 px margin of the zoom)
    inside = np.arccos(np.clip(one.bearings[:, 2], -1, 1)) < (110 - 4) / (2 * f1)
    ref = one.bearings[inside].astype(float)
    assert len(ref) > 30

    def found(b: np.ndarray) -> float:
        """Share of the 1x keypoints within 1.5 px (of the 1x view) of one of ``b``."""
        ang = np.arccos(np.clip(ref @ b.astype(float).T, -1, 1))
        return float((ang.min(axis=1) < 1.5 / f1).mean())

    coarse = found(two.bearings[two.scales == 2.0])
    fine = found(two.bearings[two.scales == 1.0])
    assert coarse > 0.5, coarse
    assert coarse > fine, (coarse, fine)


def test_keypoints_scales_default_and_cv2_size() -> None:
    kps = Keypoints(
        xy=np.array([[10.5, 20.0], [3.0, 4.0]], np.float32),
        bearings=np.array([[0, 0, 1], [0, 0, 1]], np.float32),
        scores=np.array([42.0, 30.0], np.float32),
        pixels=np.array([[10, 20], [3, 4]], np.int32),
        truncated=False,
        total=2,
        image_size_hw=(480, 640),
    )
    np.testing.assert_array_equal(kps.scales, [1.0, 1.0])
    assert [k.size for k in kps.to_cv2()] == [7.0, 7.0]
    big = Keypoints(
        *[getattr(kps, n) for n in ("xy", "bearings", "scores", "pixels")],
        False,
        2,
        (480, 640),
        np.array([1.0, 2.0]),
    )
    assert [k.size for k in big.to_cv2()] == [7.0, 14.0]
    np.testing.assert_array_equal(big.select([1]).scales, [2.0])
    np.testing.assert_array_equal(big.top(1).scales, [1.0])
    with pytest.raises(ParameterError, match="scales"):
        Keypoints(
            *[getattr(kps, n) for n in ("xy", "bearings", "scores", "pixels")],
            False,
            2,
            (480, 640),
            np.ones(3),
        )


def test_pyramid_option_errors(lens) -> None:
    for bad in ({"levels": 0}, {"levels": 2.5}, {"scale_factor": 1.0}, {"nms_radius": -1}):
        with pytest.raises(ParameterError, match=next(iter(bad))):
            SphereFastPyramid(lens, device="cpu", **bad)
