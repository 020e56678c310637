"""Ring-table layouts: memory, the radial table against the per-pixel table (cache: test_ring_cache)."""

from __future__ import annotations

import numpy as np
import pytest
import reference
from conftest import smooth_noise

from spherefast_warp import EquidistantModel, OCamModel, ParameterError, SphereFast, build_lut
from spherefast_warp.ring import AFFINE_TOL_PX


@pytest.fixture(scope="module")
def lens() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, size_hw=(120, 160), margin_px=2.0)


@pytest.fixture(scope="module")
def vga() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, size_hw=(480, 640), margin_px=2.0)


@pytest.mark.parametrize("ring", ["constant", "linear", "shape", "lens"])
def test_sphere_rings_take_12_bytes_per_pixel_within_tolerance(ring, vga):
    lut = build_lut(vga, ring=ring, cache=False)
    assert lut.layout == "affine" and lut.bytes_per_pixel == 12.0
    # the documented tolerance of the stored fixed-point ring against the float ring:
    # affine fit + 1/256 px quantisation
    assert lut.max_error_px < (0.25 if ring == "lens" else 0.08)
    exact = build_lut(vga, ring=ring, layout="exact", cache=False)
    assert exact.layout == "exact" and exact.bytes_per_pixel == 64.0
    assert exact.max_error_px <= 0.5 / 256 + 1e-9  # quantisation alone


@pytest.mark.parametrize("n", [9, 12, 16])
def test_forced_affine_layout_matches_the_reference(n, lens, device):
    lut = build_lut(lens, ring="lens", layout="affine", cache=False)
    assert lut.layout == "affine"
    det = SphereFast(lens, ring="lens", lut=lut, device=device, apex_shift=0.6, merge=0.0)
    img = smooth_noise(lens.size_hw, 20 + n)
    kps = det.detect(img, threshold=8, n=n)
    edge = det.config.resolved().edge  # the ring's default edge-response test
    pix, xy, score_fp = reference.detect(img, lut, 8, n, nonmax=True, apex_shift=0.6, edge=edge)
    np.testing.assert_array_equal(kps.pixels, pix)
    np.testing.assert_array_equal(kps.scores, (score_fp / 256.0 - 1.0).astype(np.float32))
    np.testing.assert_allclose(kps.xy, np.clip(xy, 0, None), atol=1e-4)
    assert len(kps) > 0


def test_affine_table_matches_the_ring_function_per_pixel(vga):
    radial_built = build_lut(vga, ring="constant", cache=False)
    exact = build_lut(vga, ring="constant", layout="exact", cache=False)
    assert exact.layout == "exact" and exact.bytes_per_pixel == 64.0
    both = (radial_built.mask != 0) & (exact.mask != 0)
    idx = np.nonzero(both.ravel())[0]
    a = radial_built.offsets_q()[idx] / 256.0
    b = exact.offsets_q()[idx] / 256.0
    assert np.abs(a - b).max() < 0.08
    assert abs(int(radial_built.mask.sum()) - int(exact.mask.sum())) <= 0.01 * exact.mask.sum()


def test_radial_table_is_small_and_gives_the_same_corners(lens, device):
    pixel = build_lut(lens, ring="constant", layout="affine", cache=False)
    radial = build_lut(lens, ring="constant", layout="radial", cache=False)
    assert radial.layout == "radial" and radial.nbytes < 1 << 20
    big = EquidistantModel.from_fov(190.0, size_hw=(2048, 2048))
    assert build_lut(big, ring="constant", layout="radial", cache=False).nbytes < 1 << 20
    img = smooth_noise(lens.size_hw, 11)
    a = SphereFast(lens, ring="constant", lut=pixel, device=device).detect(img, threshold=12)
    b = SphereFast(lens, ring="constant", lut=radial, device=device).detect(img, threshold=12)
    pa = {tuple(p) for p in a.pixels}
    pb = {tuple(p) for p in b.pixels}
    # float32 in-kernel ring parameters move a point by at most 1/256 px against the
    # float64 table: the same corners, up to a few whose score sits on the threshold.
    assert len(pa) > 50 and len(pa ^ pb) <= 0.02 * len(pa)


def test_real_ocam_lens_is_radially_symmetric(shared_datasets):
    model = OCamModel.from_file(shared_datasets / "jingdongzhang-fisheye-752x480/calib_results.txt")
    lut = build_lut(model, ring="constant", cache=False)
    assert lut.layout == "affine" and lut.radial is not None
    assert lut.radial.check_error_px < 0.02 and lut.max_error_px < 0.06


def test_uniform_ring_refuses_per_pixel_layouts(lens):
    with pytest.raises(ParameterError, match="unknown layout 'packed'"):
        build_lut(lens, ring="constant", layout="packed", cache=False)
    with pytest.raises(ParameterError, match="ring 'constant' is not uniform"):
        build_lut(lens, ring="constant", layout="uniform", cache=False)


def test_affine_fit_tolerance_is_documented():
    assert AFFINE_TOL_PX <= 0.25
