"""The sphere descriptor: bit-exact against the NumPy reference, projection accuracy, rim
rule, invariance, errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import real_calibration_files, smooth_noise
from descriptor_reference import describe as reference_describe

from spherefast_warp import EquidistantModel, ParameterError
from spherefast_warp.camera import (
    DoubleSphereModel,
    EUCMModel,
    KannalaBrandtModel,
    PinholeRadtanModel,
    UnifiedModel,
    load,
)
from spherefast_warp.descriptor import PATTERN, SphereDescriptor, generate_pattern
from spherefast_warp.errors import CalibrationWarning, ImageShapeError
from spherefast_warp.kernels.projection import project_on_device, projection_model


def _kb() -> KannalaBrandtModel:
    return KannalaBrandtModel(190.0, 190.0, 319.5, 239.5, (0.02, -0.01, 0.002, -0.0005), (480, 640))


def _models() -> list:
    return [
        EquidistantModel.from_fov(190.0, (480, 640)),
        _kb(),
        UnifiedModel(300.0, 300.0, 319.5, 239.5, 1.2, (480, 640), dist=(-0.1, 0.02, 1e-4, -1e-4)),
        EUCMModel(250.0, 250.0, 319.5, 239.5, 0.6, 1.1, (480, 640)),
        DoubleSphereModel(150.0, 150.0, 319.5, 239.5, -0.2, 0.6, (480, 640)),
        PinholeRadtanModel(400.0, 400.0, 319.5, 239.5, (-0.2, 0.05, 1e-4, 1e-4, 0), (480, 640)),
    ]


def _ocam_models() -> list:
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        for f in real_calibration_files():
            try:
                out.append(load(f))
            except Exception:  # a file of another format in calib-files: not an OCam model
                continue
    return out


def _rays_inside(model, n: int, seed: int) -> np.ndarray:
    """Bearings of random valid pixels of ``model``."""
    rng = np.random.default_rng(seed)
    h, w = model.size_hw
    xy = np.stack([rng.uniform(0, w - 1, 4 * n), rng.uniform(0, h - 1, 4 * n)], axis=1)
    b, ok = model.unproject(xy)
    return b[ok][:n]


def test_pattern_is_the_generator_output():
    np.testing.assert_array_equal(PATTERN, generate_pattern())
    assert PATTERN.shape == (256, 4)
    assert np.all((PATTERN[:, 0] ** 2 + PATTERN[:, 1] ** 2) <= 127**2)
    assert np.all((PATTERN[:, 2] ** 2 + PATTERN[:, 3] ** 2) <= 127**2)


@pytest.mark.parametrize("index", range(6))
def test_device_projection_matches_the_host(index, device):
    model = _models()[index]
    rays = _rays_inside(model, 2000, seed=index)
    rays *= np.random.default_rng(7).uniform(0.5, 2.0, (rays.shape[0], 1))  # any length
    xy, ok = project_on_device(model, rays, device)
    want, want_ok = model.project(rays)
    np.testing.assert_array_equal(ok, want_ok)
    np.testing.assert_allclose(xy[ok], want[ok], atol=1e-6)


def test_device_projection_matches_real_ocam_files(device):
    models = _ocam_models()
    if not models:
        pytest.skip("no real OCamCalib files (shared datasets absent)")
    for i, model in enumerate(models):
        rays = _rays_inside(model, 2000, seed=i)
        xy, ok = project_on_device(model, rays, device)
        want, want_ok = model.project(rays)
        np.testing.assert_array_equal(ok, want_ok, err_msg=str(model))
        np.testing.assert_allclose(xy[ok], want[ok], atol=1e-6, err_msg=str(model))


def _check_exact(model, device, n=150, seed=0, scales=None, mask=None):
    img = smooth_noise(model.size_hw, seed=seed, blur=2.0)
    bearings = _rays_inside(model, n, seed=seed + 1).astype(np.float32)
    d = SphereDescriptor(model, rc=3.0, device=device)
    got = d.compute(img, bearings, scales=scales, mask=mask)
    dm = projection_model(model)
    want = reference_describe(
        dm.kind, dm.params, img, bearings, d.radii(scales, n), PATTERN, d.box_frac, mask
    )
    np.testing.assert_array_equal(got.keep, want["keep"])
    assert 0 < got.keep.sum() < n  # both kept and rim-dropped keypoints are compared
    np.testing.assert_array_equal(got.descriptors, want["descriptors"])
    np.testing.assert_array_equal(got.angles, want["angles"])
    np.testing.assert_array_equal(got.image_angles, want["image_angles"])
    np.testing.assert_array_equal(got.box[got.keep], want["box"][got.keep])
    return got


def test_bit_exact_equidistant(device):
    _check_exact(EquidistantModel.from_fov(190.0, (240, 320)), device)


def test_bit_exact_kannala_brandt_with_scales(device):
    scales = np.random.default_rng(3).uniform(0.6, 2.0, 150)
    _check_exact(_kb(), device, scales=scales)


def test_bit_exact_with_mask(device):
    model = EquidistantModel.from_fov(150.0, (240, 320))
    mask = np.ones((240, 320), np.uint8)
    mask[:, 200:] = 0
    got = _check_exact(model, device, mask=mask)
    nomask = SphereDescriptor(model, rc=3.0, device=device).compute(
        smooth_noise((240, 320), 0, 2.0), _rays_inside(model, 150, 1).astype(np.float32)
    )
    assert got.keep.sum() < nomask.keep.sum()  # the mask drops patches


def test_bit_exact_real_ocam(device):
    models = _ocam_models()
    if not models:
        pytest.skip("no real OCamCalib files (shared datasets absent)")
    for i, model in enumerate(models[:3]):
        _check_exact(model, device, n=80, seed=10 + i)


def test_patch_map_is_close_to_the_exact_projection():
    """The biquadratic through 9 projected points vs projecting each sample exactly."""
    from descriptor_reference import _eval, _quad
    from descriptor_reference import project as ref_project

    model = EquidistantModel.from_fov(190.0, (480, 640))
    dm = projection_model(model)
    d = SphereDescriptor(model, rc=3.0, device="cpu")
    b = _rays_inside(model, 400, seed=5)
    inc = np.degrees(np.arccos(b[:, 2]))
    b = b[inc <= 95.0]
    r = d.radius_rad
    bx, by, bz = b.T
    inv = 1.0 / (1.0 + bz)
    e1 = np.stack([1.0 - bx * bx * inv, -bx * by * inv, -bx], 1)
    e2 = np.stack([-bx * by * inv, 1.0 - by * by * inv, -by], 1)
    px, py = np.empty((len(b), 3, 3)), np.empty((len(b), 3, 3))
    for j in range(3):
        for k in range(3):
            v = b + (j - 1) * r * e1 + (k - 1) * r * e2
            px[:, j, k], py[:, j, k], _ = ref_project(dm.kind, dm.params, *v.T)
    mx, my = _quad(px), _quad(py)
    worst = 0.0
    for a, c in np.random.default_rng(0).uniform(-1, 1, (200, 2)):
        if a * a + c * c > 1:
            continue
        v = b + a * r * e1 + c * r * e2
        exact, _ = model.project(v)
        approx = np.stack([_eval(mx, a, c), _eval(my, a, c)], 1)
        worst = max(worst, float(np.abs(approx - exact).max()))
    assert worst < 0.1, worst  # measured 0.088 px


def test_rim_rule_drops_patches_leaving_the_field_of_view():
    model = EquidistantModel.from_fov(190.0, (480, 640))
    d = SphereDescriptor(model, rc=3.0, device="cpu")
    lim = model.max_incidence
    inc = np.array([0.0, 0.5, lim - 3.0 * d.radius_rad, lim - 0.3 * d.radius_rad, lim])
    b = np.stack([np.sin(inc), np.zeros_like(inc), np.cos(inc)], 1).astype(np.float32)
    out = d.compute(smooth_noise((480, 640), 1), b)
    assert out.keep.tolist() == [True, True, True, False, False]
    assert np.all(out.descriptors[~out.keep] == 0)
    assert np.all(out.image_angles[~out.keep] == -1)
    # straight backwards: no tangent frame
    back = d.compute(smooth_noise((480, 640), 1), np.array([[0, 0, -1]], np.float32))
    assert back.keep.tolist() == [False]


def test_invariant_to_rotation_about_the_optical_axis():
    """A 90-degree turn of the camera about its axis turns the image exactly (rot90)."""
    model = EquidistantModel.from_fov(190.0, (321, 321))
    img = smooth_noise((321, 321), seed=4, blur=2.5)
    d = SphereDescriptor(model, rc=3.0, device="cpu")
    b1 = _rays_inside(model, 300, seed=6)
    # rot90 (counter-clockwise on screen): pixel (x, y) -> (y, W - 1 - x); in the camera
    # frame about the centre that is (bx, by) -> (by, -bx)
    b2 = np.stack([b1[:, 1], -b1[:, 0], b1[:, 2]], 1)
    o1 = d.compute(img, b1.astype(np.float32))
    o2 = d.compute(np.rot90(img).copy(), b2.astype(np.float32))
    both = o1.keep & o2.keep
    assert both.sum() > 100
    bits = np.unpackbits(o1.descriptors[both] ^ o2.descriptors[both], axis=1).sum(1)
    shuffled = np.unpackbits(o1.descriptors[both] ^ np.roll(o2.descriptors[both], 1, 0), axis=1)
    assert np.median(bits) <= 12, np.median(bits)
    assert np.median(shuffled.sum(1)) > 90  # unrelated patches differ in about half the bits
    turn = (o2.image_angles[both] - o1.image_angles[both]) % 360.0
    assert np.median(np.abs(turn - 270.0)) < 3.0  # image angles turn with the image


def test_errors():
    model = EquidistantModel.from_fov(190.0, (120, 160))
    d = SphereDescriptor(model, rc=3.0, device="cpu")
    img = np.zeros((120, 160), np.uint8)
    with pytest.raises(ParameterError, match=r"bearings must be \[N, 3\]"):
        d.compute(img, np.zeros((4, 2), np.float32))
    with pytest.raises(ParameterError, match="finite"):
        d.compute(img, np.full((1, 3), np.nan, np.float32))
    with pytest.raises(ParameterError, match="scales must be"):
        d.compute(img, np.array([[0, 0, 1]], np.float32), scales=[1.0, 2.0])
    with pytest.raises(ParameterError, match="scales must be"):
        d.compute(img, np.array([[0, 0, 1]], np.float32), scales=[-1.0])
    with pytest.raises(ImageShapeError):
        d.compute(np.zeros((10, 10), np.uint8), np.array([[0, 0, 1]], np.float32))
    with pytest.raises(ImageShapeError, match="mask"):
        d.compute(img, np.array([[0, 0, 1]], np.float32), mask=np.ones((3, 3)))
    with pytest.raises(ParameterError, match="box_frac"):
        SphereDescriptor(model, rc=3.0, device="cpu", box_frac=2.0)
    with pytest.raises(ParameterError, match="rc"):
        SphereDescriptor(model, rc=0.0, device="cpu")

    class Custom(EquidistantModel):
        pass

    with pytest.raises(ParameterError, match="no device projection"):
        SphereDescriptor(Custom(100.0, (79.5, 59.5), (120, 160), 190.0), rc=3.0, device="cpu")
    empty = d.compute(img, np.zeros((0, 3), np.float32))
    assert empty.descriptors.shape == (0, 32) and empty.keep.shape == (0,)


def test_blocked_integral_image_equals_the_serial_one(device):
    """CUDA's integral image (rows, then blocked columns) = the CPU's one pass = NumPy's."""
    import warp as wp
    from descriptor_reference import integral

    from spherefast_warp.descriptor import INTEGRAL_BLOCK_ROWS
    from spherefast_warp.kernels import descriptor as kd

    img = np.random.default_rng(2).integers(0, 256, (77, 53)).astype(np.uint8)
    h, w = img.shape
    blocks = (h + INTEGRAL_BLOCK_ROWS - 1) // INTEGRAL_BLOCK_ROWS
    src = wp.array(img, dtype=wp.uint8, device=device)
    s = wp.zeros((h + 1, w + 1), dtype=wp.uint32, device=device)
    carry = wp.empty((blocks, w + 1), dtype=wp.uint32, device=device)
    wp.launch(kd.integral_rows, dim=h, inputs=[src, s], device=device)
    wp.launch(
        kd.integral_col_blocks, dim=(blocks, w), inputs=[s, INTEGRAL_BLOCK_ROWS], device=device
    )
    wp.launch(kd.integral_col_carry, dim=w, inputs=[s, INTEGRAL_BLOCK_ROWS, carry], device=device)
    wp.launch(
        kd.integral_col_add, dim=(h, w), inputs=[s, INTEGRAL_BLOCK_ROWS, carry], device=device
    )
    np.testing.assert_array_equal(s.numpy(), integral(img))
    serial = wp.zeros((h + 1, w + 1), dtype=wp.uint32, device=device)
    wp.launch(kd.integral_serial, dim=1, inputs=[src, serial], device=device)
    np.testing.assert_array_equal(serial.numpy(), integral(img))
