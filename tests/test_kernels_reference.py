"""The Warp kernels reproduce the naive NumPy reference exactly, for every ring and n
(with each ring's default edge-response test)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import reference
from conftest import smooth_noise

from spherefast_warp import EquidistantModel, OCamModel, SphereFast, build_lut
from spherefast_warp.camera import from_params
from spherefast_warp.ring import RING_MODES

RINGS = sorted(RING_MODES)


@pytest.fixture(scope="module")
def small_lens() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, size_hw=(96, 128), margin_px=2.0)


@pytest.fixture(scope="module")
def luts(small_lens):
    return {ring: build_lut(small_lens, ring=ring) for ring in RINGS}


def _check_equal(det: SphereFast, img: np.ndarray, lut, t: int, n: int, shift: float) -> int:
    kps = det.detect(img, threshold=t, n=n)
    edge = det.config.resolved().edge  # the ring's default edge test (0 for planar)
    pix, xy, score_fp = reference.detect(img, lut, t, n, nonmax=True, apex_shift=shift, edge=edge)
    np.testing.assert_array_equal(kps.pixels, pix)
    np.testing.assert_array_equal(kps.scores, (score_fp / 256.0 - 1.0).astype(np.float32))
    np.testing.assert_allclose(kps.xy, np.clip(xy, 0, None), atol=1e-4)
    return len(kps)


@pytest.mark.parametrize("ring", RINGS)
def test_random_images_match_reference(ring, small_lens, luts, device):
    lut = luts[ring]
    det = SphereFast(
        small_lens, threshold=10, ring=ring, device=device, lut=lut, apex_shift=0.6, merge=0.0
    )
    found = 0
    for seed, n in zip(range(4), (9, 10, 11, 12)):
        img = smooth_noise(small_lens.size_hw, seed)
        found += _check_equal(det, img, lut, 10 + 3 * seed, n, 0.6)
    assert found > 40, "the images should produce plenty of corners to compare"


def test_arc_lengths_13_to_16_match_reference(small_lens, luts, device):
    lut = luts["constant"]
    det = SphereFast(small_lens, ring="constant", device=device, lut=lut, apex_shift=0.0, merge=0.0)
    img = smooth_noise(small_lens.size_hw, 7, blur=1.0)
    total = sum(_check_equal(det, img, lut, 5, n, 0.0) for n in (13, 14, 15, 16))
    assert total > 0


def test_without_nonmax_every_corner_is_reported(small_lens, luts, device):
    lut = luts["circle"]
    det = SphereFast(
        small_lens, ring="circle", nonmax=False, lut=lut, device=device, merge=0.0, edge=0.0
    )
    img = smooth_noise(small_lens.size_hw, 3)
    kps = det.detect(img)
    scores, _ = reference.fast_scores(img, lut, 20, 9)
    assert len(kps) == int((scores > 0).sum()) > 0
    np.testing.assert_array_equal(np.sort(kps.scores), np.sort(scores[scores > 0] / 256 - 1))


def _crop(model: OCamModel, img: np.ndarray, rows: slice, cols: slice):
    """The same lens seen through a crop of the sensor: the centre moves, nothing else."""
    params = model.params()
    xc, yc = params["center_rc"]
    params["center_rc"] = [xc - rows.start, yc - cols.start]
    crop = np.ascontiguousarray(img[rows, cols])
    params["size_hw"] = list(crop.shape)
    return from_params(params), crop


@pytest.mark.parametrize("ring", RINGS)
def test_real_images_match_reference(ring, shared_datasets, device):
    # A band from the image-circle rim to the centre of two real fisheye images: the rim
    # (strongest distortion, ring growth, masked border) and the centre are both in it,
    # at a tenth of the pixels of the whole frames.
    cases = [
        (
            "vivekmudgal-fisheye-webcam/calib_results.txt",
            "vivekmudgal-fisheye-webcam/calib_images/cal3.jpg",
        ),
        (
            "jingdongzhang-fisheye-752x480/calib_results.txt",
            "jingdongzhang-fisheye-752x480/images/m2.jpg",
        ),
    ]
    for calib, image in cases:
        full = OCamModel.from_file(shared_datasets / calib)
        img = cv2.imread(str(shared_datasets / image), cv2.IMREAD_GRAYSCALE)
        h, w = img.shape
        model, img = _crop(full, img, slice(h // 2 - 48, h // 2 + 48), slice(0, w // 2 + 16))
        lut = build_lut(model, ring=ring)
        det = SphereFast(
            model, threshold=25, ring=ring, lut=lut, device=device, apex_shift=0.6, merge=0.0
        )
        found = [_check_equal(det, img, lut, t, n, 0.6) for t, n in ((25, 9), (15, 12))]
        assert min(found) > 0, "both runs should find corners to compare"


@pytest.mark.parametrize("ring", ["shape", "circle"])
def test_merge_matches_the_reference_filtered_by_brute_force(ring, small_lens, luts, device):
    lut = luts[ring]
    det = SphereFast(
        small_lens, threshold=12, ring=ring, device=device, lut=lut, apex_shift=0.7, merge=1.3
    )
    img = smooth_noise(small_lens.size_hw, 11)
    kps = det.detect(img)
    edge = det.config.resolved().edge
    pix, xy, _ = reference.detect(img, lut, 12, 9, nonmax=True, apex_shift=0.7, edge=edge)
    r = np.rint(np.clip(xy, 0, None))
    d = np.linalg.norm(r[:, None] - r[None], axis=2)
    better = np.tril(np.ones((len(xy), len(xy)), bool), -1)
    keep = ~((d <= 1.3 * lut.rc) & better).any(axis=1)
    assert 0 < keep.sum() < len(keep)
    np.testing.assert_array_equal(kps.pixels, pix[keep])
    # each survivor sits at the mean of itself and the duplicates it suppressed
    worse = np.triu(np.ones_like(better), 1)
    means = [
        xy[np.r_[i, np.flatnonzero((d[i] <= 1.3 * lut.rc) & worse[i])]].mean(axis=0)
        for i in np.flatnonzero(keep)
    ]
    np.testing.assert_allclose(kps.xy, np.clip(means, 0, None), atol=1e-4)
