"""Automatic valid regions on synthetic frames: image circles, halos, blind spots, changes.

Every frame is generated here: a texture of random grey rectangles (strong scene edges
in every direction) inside a disc, darkened towards the rim (vignetting), blurred and
noisy, on a hard black border with a dim halo of scattered light just outside the disc.
The truth is the disc: its radius is where the grey level is halfway between the two
sides of the rim.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from spherefast_warp import EquidistantModel, ImageShapeError, ParameterError
from spherefast_warp.image_circle import fit_image_circle
from spherefast_warp.masks import load_mask
from spherefast_warp.region_tracker import ValidRegionTracker
from spherefast_warp.valid_region import (
    border_distance,
    calibration_region,
    shrink,
    valid_region,
)

H, W = 240, 320


def _gauss_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(img, (0, 0), sigma)


def texture(rng: np.random.Generator, size_hw=(H, W), n: int = 90) -> np.ndarray:
    h, w = size_hw
    img = np.full((h, w), 140.0)
    for _ in range(n):
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        dx, dy = rng.integers(6, 48, size=2)
        img[y0 : y0 + dy, x0 : x0 + dx] = rng.uniform(50, 240)
    return img


def fisheye_frame(
    rng,
    centre,
    radius,
    *,
    size_hw=(H, W),
    halo=30.0,
    halo_px=10.0,
    vignetting=0.35,
    noise=2.0,
    blind=None,
    mirror_ring=None,
):
    """A rendered circular-fisheye (or, with ``blind`` and ``mirror_ring``, catadioptric)
    frame; ``blind`` is (radius, bump) of the dark centre, ``mirror_ring`` the outer
    radius of the black ring around the mirror, beyond which the room is seen again."""
    h, w = size_hw
    yy, xx = np.mgrid[0:h, 0:w]
    d = np.hypot(xx - centre[0], yy - centre[1])
    scene = texture(rng, size_hw) * (1.0 - vignetting * (d / radius) ** 4)
    inside = np.clip(radius + 0.5 - d, 0.0, 1.0)  # anti-aliased disc
    img = scene * inside
    ring = d - radius
    img += halo * np.exp(-0.5 * ((ring - halo_px / 2) / (halo_px / 4)) ** 2) * (ring > 0)
    if mirror_ring is not None:
        img = np.where(d > mirror_ring, 0.8 * texture(rng, size_hw), img)
    if blind is not None:
        r0, bump = blind
        ang = np.arctan2(yy - centre[1], xx - centre[0])
        edge = r0 + bump * np.clip(np.cos(ang - 0.8), 0, None) ** 4  # the mount's shadow
        img *= np.clip(d - edge + 0.5, 0.0, 1.0)
        img += 3.0
    img = _gauss_blur(img.astype(np.float32), 1.0)
    img += rng.normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def lens_for(centre, rim_radius, *, size_hw=(H, W), fov_deg=190.0, beyond_px=12.0):
    """An equidistant calibration whose valid field of view ends ``beyond_px`` past the
    visible rim (as real calibrations extend a little past their data)."""
    f = (rim_radius + beyond_px) / math.radians(fov_deg / 2.0)
    return EquidistantModel(f, centre, size_hw, fov_deg)


def frames(seed, n, centre, radius, **kw):
    rng = np.random.default_rng(seed)
    return [fisheye_frame(rng, centre, radius, **kw) for _ in range(n)]


def _dist(xy, size_hw=(H, W)):
    yy, xx = np.mgrid[0 : size_hw[0], 0 : size_hw[1]]
    return np.hypot(xx - xy[0], yy - xy[1])


# -- the fit ------------------------------------------------------------------------------


@pytest.mark.parametrize("n_frames", [1, 4])
def test_circle_with_a_halo_is_found_within_a_pixel(n_frames):
    centre, radius = (161.3, 118.7), 100.0
    lens = lens_for((162.0, 118.2), radius)
    region = valid_region(lens, frames(1, n_frames, centre, radius))
    assert region.source == "frames", region.note
    c = region.outer
    assert math.hypot(c.centre_xy[0] - centre[0], c.centre_xy[1] - centre[1]) < 1.0
    assert abs(c.radius_px - radius) < 1.0
    # the halo (up to 10 px outside the circle) is excluded, the inside kept
    d = _dist(centre)
    assert not region.area[d > radius + 1.0].any()
    assert region.area[d < radius - 1.0].all()
    assert not region.mask[d > radius - region.shrink_px + 1.0].any()


def test_the_old_dark_threshold_would_have_kept_the_halo():
    # what the replaced estimate did: everything brighter than 10 grey levels
    centre, radius = (160.0, 120.0), 95.0
    img = frames(2, 1, centre, radius, halo=40.0)[0]
    d = _dist(centre)
    assert (img[(d > radius + 2) & (d < radius + 8)] > 10).mean() > 0.9
    fit = fit_image_circle(img, centre_xy=(159.0, 121.0))
    assert abs(fit.outer.radius_px - radius) < 1.0


def test_a_circle_clipped_by_the_sensor_edge():
    centre, radius = (158.6, 121.4), 150.0  # beyond the top and bottom of a 240-row frame
    lens = lens_for(centre, radius)
    region = valid_region(lens, frames(3, 3, centre, radius))
    assert region.source == "frames", region.note
    assert region.outer.visible < 0.8
    assert math.hypot(*np.subtract(region.outer.centre_xy, centre)) < 1.5
    assert abs(region.outer.radius_px - radius) < 1.5


def test_catadioptric_annulus_with_its_blind_spot():
    centre, radius = (163.2, 117.6), 100.0
    kw = dict(blind=(28.0, 10.0), mirror_ring=114.0, halo=0.0)
    lens = lens_for(centre, radius, fov_deg=270.0, beyond_px=60.0)
    region = valid_region(lens, frames(4, 4, centre, radius, **kw))
    assert region.source == "frames", region.note
    assert abs(region.outer.radius_px - radius) < 1.5
    spot = region.inner
    assert spot is not None
    d = _dist(centre)
    # the blind spot's dark disc and its bump (towards 0.8 rad) are outside the area,
    # the scene between blind spot and rim inside it; the room beyond the mirror too
    assert not region.area[d < 27.0].any()
    bump = (centre[0] + 36.0 * math.cos(0.8), centre[1] + 36.0 * math.sin(0.8))
    assert not region.area[round(bump[1]), round(bump[0])]
    assert region.area[(d > 50) & (d < 95)].all()
    assert not region.area[d > 110].any()
    assert 28.0 <= spot.radius_px <= 42.0


def test_noise_and_scene_without_a_border_fall_back_to_the_calibration():
    rng = np.random.default_rng(5)
    lens = EquidistantModel.from_fov(190.0, (H, W), margin_px=-80.0)  # circle beyond the frame
    shots = [
        np.clip(texture(rng) + rng.normal(0, 2, (H, W)), 0, 255).astype(np.uint8) for _ in range(3)
    ]
    region = valid_region(lens, shots)
    assert region.source == "calibration"
    assert "using the calibration alone" in region.note
    np.testing.assert_array_equal(region.area, calibration_region(lens))


def test_a_calibration_of_another_camera_is_detected():
    centre, radius = (160.0, 120.0), 100.0
    shots = frames(6, 2, centre, radius)
    shifted = lens_for((160.0 + 30.0, 120.0), radius)  # principal point 30 px off
    region = valid_region(shifted, shots)
    assert region.source == "calibration"
    assert "from the calibration's principal point" in region.note
    narrow = lens_for(centre, radius, beyond_px=-25.0)  # FOV ends inside the circle
    region = valid_region(narrow, shots)
    assert region.source == "calibration"
    assert "outside the calibrated field of view" in region.note
    assert not region.area[_dist(centre) > radius - 24.0].any()


# -- the mask -----------------------------------------------------------------------------


def test_the_mask_keeps_the_ring_reach_and_margin_from_the_border():
    centre, radius = (160.0, 120.0), 100.0
    region = valid_region(
        lens_for(centre, radius), frames(7, 2, centre, radius), ring_radius_px=3.0, margin_px=2.0
    )
    assert region.shrink_px == 5.0
    dist = border_distance(region.area)
    assert dist[region.mask].min() > 5.0
    assert (region.area & ~region.mask).any()
    wider = region.for_ring(6.0)
    assert wider.shrink_px == 8.0 and dist[wider.mask].min() > 8.0
    assert (wider.mask <= region.mask).all()
    per_pixel = region.for_ring(np.full((H, W), 3.0))
    np.testing.assert_array_equal(per_pixel.mask, region.mask)


def test_border_distance_ignores_the_frame_edge():
    assert np.isinf(border_distance(np.ones((5, 6), bool))).all()
    area = np.ones((5, 6), bool)
    area[:, 0] = False
    np.testing.assert_allclose(border_distance(area)[2], [0, 1, 2, 3, 4, 5])
    np.testing.assert_array_equal(shrink(area, 2.5)[0], [False, False, False, True, True, True])


def test_a_user_mask_wins(tmp_path):
    centre, radius = (160.0, 120.0), 100.0
    user = np.zeros((H, W), np.uint8)
    user[50:150, 60:200] = 1
    region = valid_region(lens_for(centre, radius), frames(8, 1, centre, radius), user_mask=user)
    assert region.source == "user" and region.outer is None
    np.testing.assert_array_equal(region.mask, user.astype(bool))
    assert region.for_ring(9.0) is region
    region.write_png(tmp_path / "m.png")
    np.testing.assert_array_equal(load_mask(tmp_path / "m.png", (H, W)), region.mask)


def test_describe_is_json_with_source_centre_and_radii():
    centre, radius = (163.2, 117.6), 100.0
    kw = dict(blind=(28.0, 0.0), mirror_ring=114.0, halo=0.0)
    lens = lens_for(centre, radius, fov_deg=270.0, beyond_px=60.0)
    d = json.loads(json.dumps(valid_region(lens, frames(9, 3, centre, radius, **kw)).describe()))
    assert d["source"] == "frames"
    np.testing.assert_allclose(d["centre_xy"], centre, atol=1.0)
    assert abs(d["radius_px"] - radius) < 1.5 and abs(d["inner_radius_px"] - 28.0) < 3.0
    assert 0.0 < d["mask_fraction"] < d["area_fraction"] < 1.0
    calib = valid_region(lens).describe()
    assert calib["source"] == "calibration" and calib["radius_px"] is None


def test_calibration_region_is_the_valid_field_of_view():
    lens = EquidistantModel.from_fov(190.0, (H, W))
    np.testing.assert_array_equal(calibration_region(lens), lens.valid_mask())


class _BadInverse(EquidistantModel):
    """An equidistant lens whose projection is 1 px off beyond 60 degrees."""

    def project(self, bearings):
        xy, ok = super().project(bearings)
        b = np.asarray(bearings, float).reshape(-1, 3)
        far = np.arccos(np.clip(b[:, 2] / np.linalg.norm(b, axis=1), -1, 1)) > math.radians(60)
        return xy + far[:, None] * np.array([1.0, 0.0]), ok


def test_calibration_region_drops_pixels_whose_round_trip_fails():
    good = EquidistantModel.from_fov(190.0, (H, W))
    bad = _BadInverse(good.f, good.center_xy, good.size_hw, good.fov_deg)
    region = calibration_region(bad)
    inc = np.nan_to_num(good.incidence_map(), nan=np.inf)
    assert region[inc < math.radians(59)].all() and not region[inc > math.radians(61)].any()
    assert calibration_region(bad, round_trip_px=1.5).sum() == good.valid_mask().sum()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(ring_radius_px=-1.0), "ring_radius_px must be a number >= 0"),
        (dict(ring_radius_px=np.zeros((3, 3))), r"an \[240, 320\] map .* shape \(3, 3\)"),
        (dict(margin_px=-0.5), "margin_px must be >= 0"),
        (dict(round_trip_px=0.0), "round_trip_px must be > 0"),
        (dict(user_mask=np.ones((10, 10))), "user mask is 10x10 but the camera is 320x240"),
    ],
)
def test_bad_options_raise(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        valid_region(EquidistantModel.from_fov(190.0, (H, W)), **kwargs)


def test_frames_of_the_wrong_size_raise():
    lens = EquidistantModel.from_fov(190.0, (H, W))
    with pytest.raises(ImageShapeError, match="is 20x10 but the detector was built for 320x240"):
        valid_region(lens, np.zeros((10, 20), np.uint8))
    with pytest.raises(ImageShapeError, match="no frames"):
        fit_image_circle([])
    with pytest.raises(ParameterError, match="warmup_frames and check_every must be >= 1"):
        ValidRegionTracker(lens, warmup_frames=0)


# -- a stream whose image changes ------------------------------------------------------------


def _stream(tracker, shots):
    return [tracker.update(s) for s in shots]


@pytest.mark.parametrize("second_radius", [112.0, 80.0])
def test_the_tracker_follows_a_changed_image_circle(second_radius):
    centre = (160.0, 120.0)
    lens = lens_for(centre, 112.0)
    tracker = ValidRegionTracker(lens, warmup_frames=4, check_every=3)
    assert tracker.region.source == "calibration"
    changed = _stream(tracker, frames(10, 6, centre, 95.0))
    assert changed[0] and tracker.region.source == "frames"
    assert abs(tracker.region.outer.radius_px - 95.0) < 1.0
    refits = tracker.refits
    # a settled region costs no refit while the image stays the same
    _stream(tracker, frames(11, 9, centre, 95.0))
    assert tracker.refits == refits
    # the lens changes: the border lights up (bigger circle) or the rim goes dark for
    # INSIDE_CHECKS checks (smaller one); then the warm-up starts again
    n = 3 * (ValidRegionTracker.INSIDE_CHECKS + 2) + 8
    _stream(tracker, frames(12, n, centre, second_radius))
    assert tracker.region.source == "frames"
    assert abs(tracker.region.outer.radius_px - second_radius) < 1.0


def test_a_tracker_with_a_user_mask_never_changes():
    user = np.ones((H, W), bool)
    tracker = ValidRegionTracker(lens_for((160.0, 120.0), 100.0), user_mask=user)
    assert not any(_stream(tracker, frames(13, 3, (160.0, 120.0), 100.0)))
    assert tracker.region.source == "user" and tracker.refits == 0
