"""The edge-response test (spherefast_warp.kernels.edge) against the NumPy reference and
on ideal geometry: corners kept, curved edges dropped, off in planar parity mode."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import reference
from conftest import smooth_noise

from spherefast_warp import DetectorConfig, EquidistantModel, SphereFast, build_lut
from spherefast_warp.config import DEFAULT_EDGE
from spherefast_warp.errors import ParameterError
from spherefast_warp.kernels.edge import EDGE_Q, edge_k


@pytest.fixture(scope="module")
def lens() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, size_hw=(96, 128), margin_px=2.0)


def _sorted_reference(img, lut, t, n, edge):
    pix, _, score_fp = reference.detect(img, lut, t, n, nonmax=True, edge=edge)
    order = np.lexsort((pix[:, 0], pix[:, 1], -score_fp))
    return pix[order], score_fp[order]


@pytest.mark.parametrize(
    ("ring", "layout"),
    [("shape", "affine"), ("circle", "uniform"), ("lens", "exact")],
)
def test_decisions_equal_the_reference_on_every_layout(ring, layout, lens, device):
    lut = build_lut(lens, ring=ring, layout=layout)
    assert lut.layout == layout
    det = SphereFast(lens, ring=ring, lut=lut, merge=0.0, apex_shift=0.0, device=device)
    paths = [True, False] if device == "cpu" else [False]  # pre-filtered and per-pixel
    dropped = 0
    for seed, t, n, edge in ((1, 10, 9, 0.1), (2, 14, 12, 0.3), (3, 8, 9, DEFAULT_EDGE)):
        img = smooth_noise(lens.size_hw, seed, blur=1.2)
        ref_pix, ref_s = _sorted_reference(img, lut, t, n, edge)
        unfiltered = len(_sorted_reference(img, lut, t, n, 0.0)[0])
        assert 0 < len(ref_pix) <= unfiltered
        dropped += unfiltered - len(ref_pix)
        for pre in paths:
            det._cpu_prefilter = pre
            kps = det.detect(img, threshold=t, n=n, edge=edge, max_keypoints=100_000)
            assert kps.total == len(ref_pix)
            np.testing.assert_array_equal(kps.pixels, ref_pix)
            np.testing.assert_array_equal(kps.scores, (ref_s / 256.0 - 1.0).astype(np.float32))
    assert dropped > 0


def test_a_higher_ratio_keeps_a_subset(lens, device):
    img = smooth_noise(lens.size_hw, 7, blur=1.2)
    det = SphereFast(lens, ring="shape", merge=0.0, threshold=10, device=device)
    kept = [
        {tuple(p) for p in det.detect(img, edge=e, max_keypoints=100_000).pixels.tolist()}
        for e in (0.0, 0.05, 0.2, 0.5, 1.0)
    ]
    for wide, narrow in zip(kept, kept[1:]):
        assert narrow <= wide
    assert len(kept[0]) > len(kept[2]) > len(kept[4])


def _render(inside: np.ndarray, size: int) -> np.ndarray:
    """An 8x supersampled binary shape, area-averaged, blurred 0.7 px, grey 60 / 180."""
    img = np.where(inside, 180.0, 60.0).astype(np.float32)
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return np.rint(cv2.GaussianBlur(img, (0, 0), 0.7)).astype(np.uint8)


@pytest.fixture(scope="module")
def narrow() -> EquidistantModel:
    return EquidistantModel.from_fov(60.0, size_hw=(72, 72))


def _grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = (np.mgrid[0 : size * 8, 0 : size * 8] + 0.5) / 8 - 0.5
    return xx, yy


def test_ideal_corners_are_kept_and_curved_edges_dropped(narrow, device):
    """At the default ratio: every detection of a square (both polarities) and of a
    60-degree triangle stays; responses inside or beside blurred discs (curved edges:
    FAST fires on them) go: all of them at a radius of 10 px (3.3 ring radii), most at
    6-8 px, where the ring's window sees the bend as nearly a corner."""
    size = narrow.size_hw[0]
    xx, yy = _grid(size)
    det = SphereFast(narrow, merge=0.0, threshold=25, device=device)
    assert det.config.resolved().edge == DEFAULT_EDGE > 0
    square = _render((np.abs(xx - 35.3) < 12) & (np.abs(yy - 36.6) < 12), size)
    ys = 56 - yy
    tri = _render((ys > 0) & (ys < np.sqrt(3) * (xx - 14)) & (ys < np.sqrt(3) * (58 - xx)), size)
    for img, corners in ((square, 4), (255 - square, 4), (tri, 2)):
        off, on = det.detect(img, edge=0.0), det.detect(img)
        assert len(off) >= corners
        np.testing.assert_array_equal(on.xy, off.xy)
    for r in (6.0, 7.0, 8.0, 10.0):
        disc = np.hypot(xx - 35.6, yy - 36.2) < r
        for img in (_render(disc, size), _render(~disc, size)):
            off, on = len(det.detect(img, edge=0.0)), len(det.detect(img))
            assert off > 0  # FAST itself fires
            assert on <= (0 if r >= 10 else 0.6 * off), (r, off, on)


def test_planar_parity_mode_has_it_off_and_other_rings_on():
    assert DetectorConfig(ring="planar").resolved().edge == 0.0
    assert DetectorConfig(ring="planar", edge=0.2).resolved().edge == 0.2
    for ring in ("auto", "shape", "circle", "lens"):
        assert DetectorConfig(ring=ring).resolved().edge == DEFAULT_EDGE
    assert DetectorConfig(ring="shape", edge=0.0).resolved().edge == 0.0


def test_fixed_point_form():
    assert edge_k(0.0) == 0
    assert edge_k(1.0) == EDGE_Q  # ratio 1: 4 det >= trace^2, only isotropic tensors
    assert edge_k(0.1) == round(EDGE_Q * 0.4 / 1.21)
    with pytest.raises(ValueError, match="edge must lie in"):
        edge_k(1.5)


@pytest.mark.parametrize("bad", [-0.1, 1.01])
def test_out_of_range_ratios_are_parameter_errors(bad, lens):
    with pytest.raises(ParameterError, match="edge"):
        DetectorConfig(edge=bad)
    det = SphereFast(lens, device="cpu")
    with pytest.raises(ParameterError, match="edge"):
        det.detect(np.zeros(lens.size_hw, np.uint8), edge=bad)
