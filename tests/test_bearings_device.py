"""Device unprojection (kernels/bearings.py) against the host's float64 ``model.unproject``."""

from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest
import warp as wp
from conftest import REPO, real_calibration_files

from spherefast_warp.camera import (
    CameraModel,
    DoubleSphereModel,
    EquidistantModel,
    EUCMModel,
    KannalaBrandtModel,
    PinholeRadtanModel,
    UnifiedModel,
    load,
)
from spherefast_warp.errors import CalibrationError, CalibrationWarning, ParameterError
from spherefast_warp.kernels.bearings import (
    BEARING_FUNCS,
    bearing_func,
    device_model,
    unproject_on_device,
)

TOLERANCE_RAD = 1e-5
SIZE = (480, 640)
# The real Basalt calibration of ../shared/datasets/matsuren-dscamera-doublesphere
# (its SOURCE.md), as in test_camera_models.py.
DS_REAL = (
    122.5533262583915,
    121.79271712838818,
    318.86121757059797,
    235.7432966284313,
    -0.02235598738719681,
    0.562863934931952,
)
FOLD = np.deg2rad(100.0)  # k1 = -1 / (3 FOLD^2): theta_d stops increasing at 100 degrees

PARAMETRIC = {
    "equidistant_190deg": EquidistantModel.from_fov(190.0, SIZE),
    "kb_strong": KannalaBrandtModel(190.0, 190.5, 320.3, 240.1, (0.02, -0.01, 3e-3, -5e-4), SIZE),
    "kb_to_180deg": KannalaBrandtModel(140.0, 140.0, 320.0, 240.0, (-0.01, 0, 0, 0), SIZE),
    "kb_fold_in_image": KannalaBrandtModel(150.0, 150.0, 320.0, 240.0, (-0.05, 0, 0, 0), SIZE),
    "kb_fold_100deg": KannalaBrandtModel(
        50.0, 50.0, 320.0, 240.0, (-1 / (3 * FOLD**2), 0, 0, 0), SIZE
    ),
    "unified_radtan": UnifiedModel(
        500.0, 502.0, 321.0, 241.0, 1.3, SIZE, dist=(-0.2, 0.05, 1e-3, -5e-4), skew=0.4
    ),
    "unified_xi_1": UnifiedModel(
        260.0, 261.0, 319.6, 240.3, 0.98, SIZE, dist=(-0.05, 0.01, 2e-4, -3e-4)
    ),
    "unified_xi_gt_1": UnifiedModel(250.0, 250.0, 320.0, 240.0, 1.8, SIZE),
    "unified_radtan_fold": UnifiedModel(
        300.0, 300.0, 320.0, 240.0, 0.9, SIZE, dist=(-0.3, 0.0, 1e-3, 0.0)
    ),
    "eucm": EUCMModel(160.0, 161.0, 320.0, 240.0, 0.62, 1.05, SIZE),
    "double_sphere_real": DoubleSphereModel(*DS_REAL, SIZE),
    "double_sphere_alpha_lt_half": DoubleSphereModel(180.0, 181.0, 320.0, 240.0, 0.3, 0.4, SIZE),
    "pinhole_radtan": PinholeRadtanModel(
        400.0, 401.0, 320.0, 240.0, (-0.28, 0.07, 1e-3, -1e-3, 0.01), SIZE
    ),
    "pinhole_radtan_fold": PinholeRadtanModel(
        400.0, 400.0, 320.0, 240.0, (-0.4, 0.0, 2e-3, -1e-3), SIZE
    ),
}
#: Models whose valid region ends at a fold of the lens map inside the image: the Newton
#: solves converge slowest there.
FOLDS = ["kb_strong", "kb_fold_in_image", "pinhole_radtan_fold", "unified_radtan_fold"]
RECORDINGS = ["fisheye_ros2_calib.txt", "fisheye_foxglove_calib.txt"]


@functools.cache
def load_ocam(path: str) -> CameraModel:
    with warnings.catch_warnings():  # premnirmal's inverse polynomial is refitted
        warnings.simplefilter("ignore", CalibrationWarning)
        return load(path)


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))


def dense_grid(model: CameraModel, step: int = 4) -> np.ndarray:
    """Every ``step``-th pixel, the four corners and the principal point, as float32 values."""
    h, w = model.size_hw
    ys, xs = np.mgrid[0:h:step, 0:w:step]
    corners = [[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], model.principal_point_xy]
    pts = np.concatenate([np.stack([xs.ravel(), ys.ravel()], 1), corners])
    # The kernels take float32 pixels: the host sees the very same values.
    return pts.astype(np.float32).astype(np.float64)


def max_error(model: CameraModel, pixels: np.ndarray, device: str) -> tuple[float, int]:
    """Largest angle (rad) between device and host bearings over the host-valid pixels."""
    ref, valid = model.unproject(pixels)
    got = unproject_on_device(model, pixels, device)
    assert got.shape == (len(pixels), 3) and got.dtype == np.float32
    got = got.astype(np.float64)
    err = angle_between(got[valid], ref[valid])
    np.testing.assert_allclose(np.linalg.norm(got[valid], axis=1), 1.0, atol=1e-6)
    return float(err.max()), int(valid.sum())


# Accuracy on a dense grid, every model -----------------------------------------------------


@pytest.mark.parametrize("name", sorted(PARAMETRIC))
def test_parametric_models_match_the_host(name: str, device: str) -> None:
    model = PARAMETRIC[name]
    err, n_valid = max_error(model, dense_grid(model), device)
    assert n_valid > 500
    assert err < TOLERANCE_RAD, f"{name}: {err:.2e} rad"  # measured <= 1.9e-7


@pytest.mark.parametrize("name", RECORDINGS)
def test_recording_calibrations_match_the_host(name: str, device: str) -> None:
    model = load_ocam(str(REPO / "recordings" / name))
    err, n_valid = max_error(model, dense_grid(model), device)
    assert n_valid == len(dense_grid(model))
    assert err < TOLERANCE_RAD, f"{name}: {err:.2e} rad"  # measured <= 4.5e-7


_REAL = real_calibration_files() or [
    pytest.param(None, marks=pytest.mark.skip(reason="../shared/datasets is absent"))
]


@pytest.mark.parametrize("path", _REAL, ids=lambda p: p and f"{p.parent.name}/{p.name}")
def test_real_ocamcalib_files_match_the_host(path, device: str) -> None:
    model = load_ocam(str(path))
    err, n_valid = max_error(model, dense_grid(model), device)
    assert n_valid > 0.9 * len(dense_grid(model))
    assert err < TOLERANCE_RAD, f"{path.name}: {err:.2e} rad"  # measured <= 5.3e-7


@pytest.mark.parametrize("name", FOLDS)
def test_newton_converges_at_the_rim(name: str, device: str) -> None:
    """Sub-pixel points within 4 px of the fold, where the host's valid region ends."""
    model = PARAMETRIC[name]
    h, w = model.size_hw
    rng = np.random.default_rng(7)
    pts = rng.uniform((0, 0), (w - 1, h - 1), size=(100_000, 2)).astype(np.float32)
    pts = pts.astype(np.float64)
    _, valid = model.unproject(pts)
    radius = np.hypot(*(pts - model.principal_point_xy).T)
    rim = pts[valid & (radius > radius[valid].max() - 4.0)]
    assert len(rim) > 100 and (~valid).any()
    err, _ = max_error(model, rim, device)
    assert err < TOLERANCE_RAD, f"{name}: {err:.2e} rad"  # measured <= 6e-8 (16 steps)


# Special pixels ----------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PARAMETRIC) + ["ocam"])
def test_centre_rim_and_invalid_pixels_give_finite_output(name: str, device: str) -> None:
    model = (
        load_ocam(str(REPO / "recordings" / RECORDINGS[0])) if name == "ocam" else PARAMETRIC[name]
    )
    h, w = model.size_hw
    cx, cy = model.principal_point_xy
    pts = np.array(
        [
            [cx, cy],
            [cx + 1e-3, cy],
            [cx, cy - 1e-3],  # at and next to the centre
            [0, 0],
            [w - 1, h - 1],
            [-0.5, cy],
            [cx, h - 0.5],  # corners, rim
            [-3 * w, -3 * h],
            [4 * w, cy],
            [1e5, 1e5],  # far outside: invalid for most
            [np.nan, cy],
            [cx, np.inf],  # not pixels at all
        ]
    )
    got = unproject_on_device(model, pts, device)
    assert np.isfinite(got).all()
    norms = np.linalg.norm(got, axis=1)
    # Documented: a unit vector, or (0, 0, 0) where the formula has no finite value.
    assert np.all((np.abs(norms - 1) < 1e-6) | (norms == 0)), norms
    # The principal point rounded to float32 is up to 2e-5 px off the axis.
    np.testing.assert_allclose(got[0], (0.0, 0.0, 1.0), atol=1e-6)
    np.testing.assert_array_equal(got[-2:], 0.0)
    _, valid = model.unproject(pts[:3])
    assert valid.all()


def test_an_empty_batch_gives_an_empty_result(device: str) -> None:
    got = unproject_on_device(PARAMETRIC["eucm"], np.zeros((0, 2)), device)
    assert got.shape == (0, 3) and got.dtype == np.float32


# Description and dispatch ------------------------------------------------------------------


def test_every_kind_is_described_and_has_a_function() -> None:
    models = [*PARAMETRIC.values(), load_ocam(str(REPO / "recordings" / RECORDINGS[0]))]
    kinds = {device_model(m).kind for m in models}
    assert kinds == set(BEARING_FUNCS)
    dm = device_model(PARAMETRIC["equidistant_190deg"])
    eq = PARAMETRIC["equidistant_190deg"]
    np.testing.assert_array_equal(dm.params, [eq.f, *eq.center_xy])
    assert dm.params.dtype == np.float64 and not dm.params.flags.writeable


def test_ocam_params_hold_the_centre_inverse_affine_and_polynomial() -> None:
    model = load_ocam(str(REPO / "recordings" / RECORDINGS[1]))
    p = device_model(model).params
    c, d, e = model.affine
    np.testing.assert_allclose(p[2:6].reshape(2, 2) @ [[c, d], [e, 1.0]], np.eye(2), atol=1e-15)
    np.testing.assert_array_equal(p[:2], model.center_rc)
    np.testing.assert_array_equal(p[6:], model.pol)


class _Shifted(EquidistantModel):
    """A subclass that changes the map: the device must not assume its parent's."""

    def unproject(self, pixels_xy):
        b, ok = super().unproject(pixels_xy)
        return -b, ok


class _Custom(CameraModel):
    size_hw = (4, 4)
    principal_point_xy = (1.5, 1.5)
    focal_px = 1.0
    max_incidence = 1.0

    def unproject(self, pixels_xy):
        raise NotImplementedError

    def project(self, bearings):
        raise NotImplementedError

    def params(self):
        return {"type": "custom"}


@pytest.mark.parametrize("model", [_Custom(), _Shifted(100.0, (2.0, 2.0), (4, 4), 180.0)])
def test_unknown_models_have_no_device_description(model, device: str) -> None:
    assert device_model(model) is None
    with pytest.raises(ParameterError, match=f"{type(model).__name__} has no device"):
        unproject_on_device(model, [[0.0, 0.0]], device)


def test_unknown_kind_is_a_parameter_error() -> None:
    with pytest.raises(ParameterError, match="no device unprojection for kind 'fov'"):
        bearing_func("fov")


def test_pixels_must_be_n_by_2(device: str) -> None:
    with pytest.raises(CalibrationError, match=r"pixels_xy must have shape \[N, 2\], got \(3,\)"):
        unproject_on_device(PARAMETRIC["eucm"], [1.0, 2.0, 3.0], device)


@functools.cache
def _static_kernel(kind: str) -> wp.Kernel:
    """How a detector kernel picks the function: ``wp.static`` at build time."""

    @wp.kernel(enable_backward=False, module="unique")
    def lift_rows(
        params: wp.array(dtype=wp.float64),
        xy: wp.array2d(dtype=wp.float32),
        out: wp.array(dtype=wp.vec3),
    ):
        i = wp.tid()
        out[i] = wp.static(bearing_func(kind))(params, xy[i, 0], xy[i, 1])

    return lift_rows


def test_bearing_func_works_through_wp_static_in_another_kernel(device: str) -> None:
    model = PARAMETRIC["double_sphere_real"]
    pts = dense_grid(model, step=16).astype(np.float32)
    dm = device_model(model)
    out = wp.empty(len(pts), dtype=wp.vec3, device=device)
    wp.launch(
        _static_kernel(dm.kind),
        dim=len(pts),
        inputs=[dm.to_warp(device), wp.array(pts, dtype=wp.float32, device=device)],
        outputs=[out],
        device=device,
    )
    np.testing.assert_array_equal(out.numpy(), unproject_on_device(model, pts, device))
