"""The parametric lens models: round trips, closed-form validity, OpenCV and paper formulas."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from spherefast_warp import SphereFast
from spherefast_warp.camera import (
    DoubleSphereModel,
    EquidistantModel,
    EUCMModel,
    KannalaBrandtModel,
    PinholeRadtanModel,
    UnifiedModel,
    from_params,
)
from spherefast_warp.errors import CalibrationError
from spherefast_warp.evaluation.render import render
from spherefast_warp.evaluation.scenes import Polygons, Quad, Scene

SIZE = (480, 640)
# The real Basalt calibration of ../shared/datasets/matsuren-dscamera-doublesphere (SOURCE.md).
DS_REAL = (
    122.5533262583915,
    121.79271712838818,
    318.86121757059797,
    235.7432966284313,
    -0.02235598738719681,
    0.562863934931952,
)


def make_models() -> dict[str, object]:
    return {
        "kb": KannalaBrandtModel(190.0, 190.5, 320.3, 240.1, (0.02, -0.01, 0.003, -5e-4), SIZE),
        "kb_to_180deg": KannalaBrandtModel(
            140.0, 140.0, 320.0, 240.0, (-0.01, 0.0, 0.0, 0.0), SIZE
        ),
        "unified_radtan": UnifiedModel(
            500.0, 502.0, 321.0, 241.0, 1.3, SIZE, dist=(-0.2, 0.05, 1e-3, -5e-4), skew=0.4
        ),
        "unified_xi_gt_1": UnifiedModel(250.0, 250.0, 320.0, 240.0, 1.8, SIZE),
        "ds_real": DoubleSphereModel(*DS_REAL, SIZE),
        "ds_alpha_lt_half": DoubleSphereModel(180.0, 181.0, 320.0, 240.0, 0.3, 0.4, SIZE),
        "eucm": EUCMModel(160.0, 161.0, 320.0, 240.0, 0.62, 1.05, SIZE),
        "pinhole_radtan": PinholeRadtanModel(
            400.0, 401.0, 320.0, 240.0, (-0.28, 0.07, 1e-3, -1e-3, 0.01), SIZE
        ),
    }


MODELS = make_models()


@pytest.fixture(params=sorted(MODELS))
def model(request: pytest.FixtureRequest):
    return MODELS[request.param]


def random_bearings(n: int, seed: int) -> np.ndarray:
    b = np.random.default_rng(seed).normal(size=(n, 3))
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))


# Round trips --------------------------------------------------------------------------


def test_pixel_round_trip_over_the_valid_region(model) -> None:
    rng = np.random.default_rng(1)
    h, w = model.size_hw
    pixels = np.concatenate(
        [model.pixel_grid(), rng.uniform((-0.5, -0.5), (w - 0.5, h - 0.5), size=(20000, 2))]
    )
    bearings, valid = model.unproject(pixels)
    assert valid.sum() > 50000  # catadioptric (xi > 1) images are mostly outside the circle
    np.testing.assert_allclose(np.linalg.norm(bearings[valid], axis=1), 1.0, atol=1e-12)
    back, ok = model.project(bearings[valid])
    assert ok.all()
    assert np.abs(back - pixels[valid]).max() < 1e-6


def test_bearing_round_trip_over_the_valid_cone(model) -> None:
    bearings = random_bearings(50000, seed=2)
    pixels, valid = model.project(bearings)
    theta = np.arccos(np.clip(bearings[:, 2], -1, 1))
    np.testing.assert_array_equal(valid, theta <= model.max_incidence + 1e-12)
    back, ok = model.unproject(pixels[valid])
    assert ok.all()
    # Near a fold of the lens map (the KB monotonic limit) angles lose digits: 1e-7 rad.
    assert angle_between(back, bearings[valid]).max() < 1e-6


def test_project_accepts_any_length_and_rejects_zero(model) -> None:
    b = random_bearings(100, seed=3) * np.array([[0.5], [7.0]] * 50)
    b[:, 2] = np.abs(b[:, 2])  # in front of the camera: valid for every model here
    px_scaled, ok = model.project(b)
    px_unit, _ = model.project(b / np.linalg.norm(b, axis=1, keepdims=True))
    np.testing.assert_allclose(px_scaled[ok], px_unit[ok], atol=1e-9)
    _, ok0 = model.project([[0.0, 0.0, 0.0], [np.nan, 0.0, 1.0]])
    assert ok0.tolist() == [False, False]


def test_focal_px_is_pixels_per_radian_at_the_axis(model) -> None:
    eps = 1e-6
    px, _ = model.project(
        [[0.0, 0.0, 1.0], [np.sin(eps), 0.0, np.cos(eps)], [0.0, np.sin(eps), np.cos(eps)]]
    )
    gain_x, gain_y = (px[1, 0] - px[0, 0]) / eps, (px[2, 1] - px[0, 1]) / eps
    np.testing.assert_allclose(np.sqrt(gain_x * gain_y), model.focal_px, rtol=1e-5)
    np.testing.assert_allclose(px[0], model.principal_point_xy, atol=1e-12)


def test_params_round_trip(model) -> None:
    again = from_params(model.params())
    assert type(again) is type(model)
    assert again.fingerprint() == model.fingerprint()
    b = random_bearings(1000, seed=4)
    np.testing.assert_array_equal(again.project(b)[0], model.project(b)[0])


# Closed-form validity -------------------------------------------------------------------


def ds_w2(xi: float, alpha: float) -> float:
    w1 = alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha
    return (w1 + xi) / np.sqrt(2 * w1 * xi + xi * xi + 1)


@pytest.mark.parametrize("xi, alpha", [(-0.2, 0.6), (0.3, 0.4), (0.0, 0.5), (-0.02, 0.56)])
def test_double_sphere_validity_is_usenkos_closed_form(xi: float, alpha: float) -> None:
    # A small focal length so that the image border does not cut the model's own limit.
    cam = DoubleSphereModel(20.0, 20.0, 320.0, 240.0, xi, alpha, SIZE)
    limit = np.arccos(-ds_w2(xi, alpha))
    assert cam._incidence_limit() == pytest.approx(limit, abs=1e-12)
    assert cam.max_incidence <= limit
    th = limit + np.array([-1e-6, 1e-6])
    _, ok = cam._project_unit(np.stack([np.sin(th), 0 * th, np.cos(th)], axis=1))
    assert ok.tolist() == [True, limit > np.pi - 1e-3]  # beyond 180 degrees wraps around
    if alpha > 0.5:  # pixels beyond r^2 = 1 / (2 alpha - 1) do not lift
        r = 1.0 / np.sqrt(2 * alpha - 1)
        _, ok = cam.unproject([[320.0 + 20.0 * r * 0.999, 240.0], [320 + 20.0 * r * 1.001, 240]])
        assert ok.tolist() == [True, False]


@pytest.mark.parametrize("xi, limit_deg", [(0.5, 120.0), (1.0, 180.0), (2.0, 120.0)])
def test_unified_validity_is_z_greater_than_minus_w(xi: float, limit_deg: float) -> None:
    cam = UnifiedModel(10.0, 10.0, 320.0, 240.0, xi, SIZE)
    assert cam._incidence_limit() == pytest.approx(np.deg2rad(limit_deg), abs=1e-12)
    assert cam.max_incidence <= cam._incidence_limit()
    if xi > 1:  # the lift has a closed-form edge, r^2 = 1 / (xi^2 - 1), inside the image
        assert cam.max_incidence == cam._incidence_limit()
    th = np.deg2rad(limit_deg) + np.array([-1e-6, 1e-6])
    _, ok = cam._project_unit(np.stack([np.sin(th), 0 * th, np.cos(th)], axis=1))
    assert ok.tolist() == [True, xi == 1.0]  # xi = 1 is valid up to 180 degrees


def test_unified_with_distortion_stops_where_radtan_folds() -> None:
    # r (1 + k1 r^2) folds at r^2 = -1 / (3 k1): with k1 = -0.1, r = 1.826.
    cam = UnifiedModel(10.0, 10.0, 320.0, 240.0, 0.5, SIZE, dist=(-0.1, 0.0, 0.0, 0.0))
    r = np.sqrt(1 / 0.3)
    factor = (0.5 + np.sqrt(1 + 0.75 * r * r)) / (1 + r * r)
    assert cam.max_incidence == pytest.approx(np.arctan2(factor * r, factor - 0.5), abs=1e-12)


@pytest.mark.parametrize("alpha, beta", [(0.62, 1.05), (0.7, 0.5), (0.4, 2.0)])
def test_eucm_validity_matches_a_bisection_of_z_equals_minus_w_rho(alpha, beta) -> None:
    cam = EUCMModel(5.0, 5.0, 320.0, 240.0, alpha, beta, SIZE)
    w = alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha
    lo, hi = 0.0, np.pi
    for _ in range(200):  # z + w rho changes sign once along the meridian
        mid = 0.5 * (lo + hi)
        z, s = np.cos(mid), np.sin(mid)
        lo, hi = (mid, hi) if z + w * np.sqrt(beta * s * s + z * z) > 0 else (lo, mid)
    assert cam._incidence_limit() == pytest.approx(lo, abs=1e-12)
    assert cam.max_incidence <= lo + 1e-12


def test_kannala_brandt_stops_where_theta_d_stops_increasing() -> None:
    # theta_d = theta (1 + k1 theta^2) turns at theta^2 = -1 / (3 k1): 100 degrees here.
    turn = np.deg2rad(100.0)
    cam = KannalaBrandtModel(50.0, 50.0, 320.0, 240.0, (-1 / (3 * turn**2), 0, 0, 0), SIZE)
    assert cam.theta_mono == pytest.approx(turn, abs=1e-12)
    assert cam.max_incidence == pytest.approx(turn, abs=1e-12)
    th = turn + np.array([-1e-6, 1e-6])
    _, ok = cam.project(np.stack([np.sin(th), 0 * th, np.cos(th)], axis=1))
    assert ok.tolist() == [True, False]


def test_kannala_brandt_max_incidence_option_and_image_border() -> None:
    cam = KannalaBrandtModel(140.0, 140.0, 320.0, 240.0, (0, 0, 0, 0), SIZE)
    # The farthest pixel corner is |(320.5, 240.5)| / 140 rad off the axis.
    assert cam.max_incidence == pytest.approx(np.hypot(320.5, 240.5) / 140.0, abs=1e-12)
    capped = KannalaBrandtModel(
        140.0, 140.0, 320.0, 240.0, (0, 0, 0, 0), SIZE, max_incidence_deg=95.0
    )
    assert capped.max_incidence == pytest.approx(np.deg2rad(95.0), abs=1e-12)


def test_kannala_brandt_beyond_90_degrees_equals_the_equidistant_model() -> None:
    kb = KannalaBrandtModel(140.0, 140.0, 319.5, 239.5, (0, 0, 0, 0), SIZE)
    eq = EquidistantModel(140.0, (319.5, 239.5), SIZE, fov_deg=220.0)
    b = random_bearings(20000, seed=5)
    b = b[np.arccos(b[:, 2]) < np.deg2rad(110.0)]
    assert (b[:, 2] < 0).sum() > 1000
    np.testing.assert_allclose(kb.project(b)[0], eq.project(b)[0], atol=1e-9)
    px = eq.project(b)[0]
    np.testing.assert_allclose(kb.unproject(px)[0], eq.unproject(px)[0], atol=1e-12)


# Agreement with OpenCV and with the papers' formulas ------------------------------------


def points_in_front(n: int, seed: int, max_deg: float) -> np.ndarray:
    b = random_bearings(4 * n, seed)
    return b[np.arccos(b[:, 2]) < np.deg2rad(max_deg)][:n] * 3.0


def test_kannala_brandt_matches_cv2_fisheye_project_points() -> None:
    cam = KannalaBrandtModel(
        310.0, 305.0, 640.2, 480.7, (0.05, -0.02, 0.004, -3e-4), (960, 1280), skew=0.9
    )
    pts = points_in_front(5000, seed=6, max_deg=89.0)
    k = np.array([[cam.fx, cam.skew, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    ref, _ = cv2.fisheye.projectPoints(
        pts[:, None, :], np.zeros(3), np.zeros(3), k, cam.k, alpha=cam.skew / cam.fx
    )
    ours, ok = cam.project(pts)
    assert ok.all()
    assert np.abs(ours - ref[:, 0, :]).max() < 1e-4
    # And the inverse: cv2.fisheye.undistortPoints gives x/z, y/z of our bearings.
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14)
    # cv2.fisheye.undistortPoints ignores the skew: compare its inverse without one.
    cam = KannalaBrandtModel(cam.fx, cam.fy, cam.cx, cam.cy, cam.k, cam.size_hw)
    k[0, 1] = 0.0
    ours, _ = cam.project(pts)
    und = cv2.fisheye.undistortPoints(ours[:, None, :], k, cam.k, criteria=crit)[:, 0, :]
    b, ok = cam.unproject(ours)
    small = np.arccos(b[:, 2]) < np.deg2rad(80.0)  # x/z is ill-conditioned near 90 degrees
    np.testing.assert_allclose(und[small], b[small, :2] / b[small, 2:], atol=1e-7)


def test_pinhole_radtan_matches_cv2_project_and_undistort_points() -> None:
    cam = MODELS["pinhole_radtan"]
    pts = points_in_front(5000, seed=7, max_deg=50.0)
    k = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k, cam.dist)
    ours, ok = cam.project(pts)
    assert ok.all()
    assert np.abs(ours - ref[:, 0, :]).max() < 1e-4
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    und = cv2.undistortPoints(ours[:, None, :], k, cam.dist, criteria=crit)[:, 0, :]
    b, _ = cam.unproject(ours)
    np.testing.assert_allclose(und, b[:, :2] / b[:, 2:], atol=1e-7)


def mei_reference(points: np.ndarray, cam: UnifiedModel) -> np.ndarray:
    """Mei & Rives 2007, eqs. 1-4, one point at a time (cv2.omnidir.projectPoints)."""
    k1, k2, p1, p2 = cam.dist[:4]
    out = []
    for x, y, z in points:
        n = np.sqrt(x * x + y * y + z * z)
        xs, ys, zs = x / n, y / n, z / n
        mx, my = xs / (zs + cam.xi), ys / (zs + cam.xi)
        r2 = mx * mx + my * my
        radial = 1 + k1 * r2 + k2 * r2 * r2
        dx = mx * radial + 2 * p1 * mx * my + p2 * (r2 + 2 * mx * mx)
        dy = my * radial + p1 * (r2 + 2 * my * my) + 2 * p2 * mx * my
        out.append((cam.fx * dx + cam.skew * dy + cam.cx, cam.fy * dy + cam.cy))
    return np.array(out)


def test_unified_matches_cv2_omnidir_or_meis_formulas() -> None:
    cam = MODELS["unified_radtan"]
    pts = points_in_front(3000, seed=8, max_deg=100.0)
    if hasattr(cv2, "omnidir"):  # opencv-contrib: compare to OpenCV itself
        k = np.array([[cam.fx, cam.skew, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
        ref = cv2.omnidir.projectPoints(
            pts[:, None, :], np.zeros(3), np.zeros(3), k, cam.xi, cam.dist[None, :4]
        )[0][:, 0, :]
    else:
        ref = mei_reference(pts, cam)
    ours, ok = cam.project(pts)
    assert ok.all()
    assert np.abs(ours - ref).max() < 1e-4


def test_unified_with_xi_zero_is_opencvs_pinhole() -> None:
    cam = UnifiedModel(400.0, 401.0, 320.0, 240.0, 0.0, SIZE, dist=(-0.2, 0.05, 1e-3, -5e-4))
    pts = points_in_front(3000, seed=9, max_deg=45.0)
    k = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k, cam.dist[:4])
    assert np.abs(cam.project(pts)[0] - ref[:, 0, :]).max() < 1e-4


def ds_reference(points: np.ndarray, fx, fy, cx, cy, xi, alpha) -> np.ndarray:
    """Usenko et al. 2018, eqs. 40-41, one point at a time."""
    out = []
    for x, y, z in points:
        d1 = np.sqrt(x * x + y * y + z * z)
        d2 = np.sqrt(x * x + y * y + (xi * d1 + z) ** 2)
        den = alpha * d2 + (1 - alpha) * (xi * d1 + z)
        out.append((fx * x / den + cx, fy * y / den + cy))
    return np.array(out)


def test_double_sphere_matches_usenkos_formulas() -> None:
    cam = MODELS["ds_real"]
    pts = points_in_front(3000, seed=10, max_deg=120.0)
    ours, ok = cam.project(pts)
    assert ok.all()
    assert np.abs(ours - ds_reference(pts, *DS_REAL)).max() < 1e-4


def test_eucm_matches_khomutenkos_formulas() -> None:
    cam = MODELS["eucm"]
    pts = points_in_front(3000, seed=11, max_deg=110.0)
    ref = []
    for x, y, z in pts:  # Khomutenko et al. 2016, eq. 6 (Usenko's notation)
        rho = np.sqrt(cam.beta * (x * x + y * y) + z * z)
        den = cam.alpha * rho + (1 - cam.alpha) * z
        ref.append((cam.fx * x / den + cam.cx, cam.fy * y / den + cam.cy))
    ours, ok = cam.project(pts)
    assert ok.all()
    assert np.abs(ours - np.array(ref)).max() < 1e-4


def test_special_cases_coincide_across_models() -> None:
    b = points_in_front(3000, seed=12, max_deg=100.0)
    uni = UnifiedModel(300.0, 302.0, 320.0, 240.0, 0.7, SIZE)
    ds0 = DoubleSphereModel(300.0, 302.0, 320.0, 240.0, 0.7, 0.0, SIZE)  # alpha = 0: UCM
    np.testing.assert_allclose(ds0.project(b)[0], uni.project(b)[0], atol=1e-9)
    a = 0.7 / 1.7  # EUCM with beta = 1 is UCM: xi = a / (1 - a), f = f_eucm / (1 - a)
    eucm = EUCMModel(300.0 * (1 - a), 302.0 * (1 - a), 320.0, 240.0, a, 1.0, SIZE)
    np.testing.assert_allclose(eucm.project(b)[0], uni.project(b)[0], atol=1e-9)
    ucm = UnifiedModel.from_ucm(300.0 * (1 - a), 302.0 * (1 - a), 320.0, 240.0, a, SIZE)
    np.testing.assert_allclose(ucm.project(b)[0], uni.project(b)[0], atol=1e-9)


# Conversion: fit one model to another on bearings ----------------------------------------


def test_kannala_brandt_fitted_to_the_real_double_sphere_agrees_to_a_hundredth_of_a_pixel() -> None:
    ds = MODELS["ds_real"]
    fx, fy, cx, cy, xi, _ = DS_REAL
    pixels = ds.pixel_grid()[::7]
    b, ok = ds.unproject(pixels)
    inside = ok & (np.arccos(b[:, 2]) < np.deg2rad(95.0))  # the image circle (sample.jpg)
    b, pixels = b[inside], pixels[inside]
    # Same axis, same aspect: theta_d = |K^-1 p| with K's focal = DS's focal at the axis.
    f_kb = np.array([fx, fy]) / (1 + xi)
    theta = np.arctan2(np.hypot(b[:, 0], b[:, 1]), b[:, 2])
    theta_d = np.hypot(*((pixels - (cx, cy)) / f_kb).T)
    basis = np.stack([theta ** (2 * i + 3) for i in range(4)], axis=1)
    k, *_ = np.linalg.lstsq(basis, theta_d - theta, rcond=None)
    kb = KannalaBrandtModel(f_kb[0], f_kb[1], cx, cy, k, SIZE)
    px, ok = kb.project(b)
    assert ok.all()
    err = np.abs(px - pixels).max()
    assert err < 0.01, err  # measured 1.4e-3 px


# Errors ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: KannalaBrandtModel(np.nan, 200, 320, 240, (0,) * 4, SIZE), "fx must be finite"),
        (lambda: KannalaBrandtModel(2e7, 200, 320, 240, (0,) * 4, SIZE), "fx = .* sane range"),
        (lambda: KannalaBrandtModel(200, 200, 320, 240, (0,) * 3, SIZE), "4 coefficients"),
        (lambda: KannalaBrandtModel(200, 200, 320, 240, (-50, 0, 0, 0), SIZE), "stops increasing"),
        (lambda: KannalaBrandtModel(200, 200, 320, 240, (0, np.inf, 0, 0), SIZE), "k2 must be"),
        (lambda: DoubleSphereModel(200, 200, 320, 240, 0.1, 1.5, SIZE), "alpha = 1.5"),
        (lambda: DoubleSphereModel(200, 200, 320, 240, -3.0, 0.5, SIZE), "xi = -3.0"),
        (lambda: EUCMModel(200, 200, 320, 240, 0.5, -1.0, SIZE), "beta = -1.0"),
        (lambda: UnifiedModel(200, 200, 320, 240, 1.0, SIZE, dist=(0, 0, 0)), "4 or 5"),
        (lambda: UnifiedModel(200, 200, 320, 240, 1.0, SIZE, dist=(0,) * 5 + (1,)), "4 or 5"),
        (lambda: PinholeRadtanModel(200, 200, 320, 240, (0,) * 4, (0, 640)), "image size"),
        (lambda: PinholeRadtanModel(200, 200, 1e5, 240, (0,) * 4, SIZE), "cx = "),
        (lambda: PinholeRadtanModel(200, 20, 320, 240, (0,) * 4, SIZE), "fx / fy"),
    ],
)
def test_bad_parameters_raise_calibration_error(build, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        build()


# End to end: render through each model, detect through the same model -------------------


def squares_wall(depth_m: float = 1.0, half_m: float = 3.0, side_m: float = 0.25) -> Scene:
    """A wall facing the camera at z = depth with dark squares (L-corners) on light grey."""
    origin = np.array([-half_m, half_m, depth_m])
    axis_u, axis_v = np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])  # normal -z
    polys, corners = [], []
    for a in np.arange(0.2, 2 * half_m - side_m, 2 * side_m):
        for b in np.arange(0.2, 2 * half_m - side_m, 2 * side_m):
            sq = np.array([[a, b], [a + side_m, b], [a + side_m, b + side_m], [a, b + side_m]])
            polys.append((sq, 40.0))
            corners.append(origin + sq[:, :1] * axis_u + sq[:, 1:] * axis_v)
    quad = Quad(origin, axis_u, axis_v, (2 * half_m, 2 * half_m), Polygons(200.0, tuple(polys)))
    pts = np.concatenate(corners)
    return Scene("squares_wall", (quad,), pts, np.array(["l"] * len(pts)))


SMALL = (240, 320)
E2E_MODELS = {
    "kannala_brandt": KannalaBrandtModel(
        80.0, 80.5, 160.2, 120.1, (0.02, -0.01, 3e-3, -5e-4), SMALL
    ),
    "unified_radtan": UnifiedModel(
        250.0, 251.0, 160.5, 120.5, 1.3, SMALL, dist=(-0.2, 0.05, 1e-3, -5e-4)
    ),
    "double_sphere_real": MODELS["ds_real"],
    "eucm": EUCMModel(80.0, 80.5, 160.0, 120.0, 0.62, 1.05, SMALL),
    "pinhole_radtan": PinholeRadtanModel(
        160.0, 160.5, 160.0, 120.0, (-0.28, 0.07, 1e-3, -1e-3, 0.01), SMALL
    ),
}


@pytest.mark.parametrize("name", sorted(E2E_MODELS))
def test_detector_finds_the_projected_corners_through_every_model(name: str, device) -> None:
    cam = E2E_MODELS[name]
    # Blur and noise break the equal-score plateaus of a perfect render, which strict
    # 3x3 non-maximum suppression (ours and OpenCV's) would otherwise remove entirely.
    view = render(cam, squares_wall(), supersample=2, blur_sigma=0.8, noise_sigma=2.0, seed=1)
    kps = SphereFast(cam, threshold=30, device=device).detect(view.image)
    truth = view.corners_xy[view.corners_visible & (view.incidence < np.deg2rad(60.0))]
    assert len(truth) >= 60
    dist = np.linalg.norm(kps.xy[:, None, :].astype(np.float64) - truth[None], axis=2)
    assert (dist.min(axis=0) < 2.0).mean() >= 0.95  # recall within 2 px
    assert np.median(dist.min(axis=0)) < 1.0
    central = np.arccos(np.clip(kps.bearings[:, 2], -1, 1)) < np.deg2rad(55.0)
    every = view.corners_xy[view.corners_visible]
    near = np.linalg.norm(kps.xy[central][:, None, :] - every[None], axis=2).min(axis=1)
    assert central.sum() >= 50
    assert (near < 3.0).mean() >= 0.95  # precision within 3 px
