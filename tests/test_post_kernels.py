"""The device post-processing (merge, order, truncation, clipping) equals the NumPy merge.

``tests/merge_reference.py`` is the NumPy merge the detector used before it moved onto the
device; it stays here as the reference. The kernels are fed crafted candidate lists full
of ties (equal scores, equal rounded positions, positions at exactly .5 where rounding
goes half to even), and whole detections are compared with the reference pipeline.
"""

from __future__ import annotations

import numpy as np
import pytest
import reference
from conftest import smooth_noise
from merge_reference import merge_positions

from spherefast_warp import DetectorConfig, EquidistantModel, SphereFast, build_lut
from spherefast_warp.kernels import nms_kernel, output_kernel, score_kernel


@pytest.fixture(scope="module")
def lens() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, size_hw=(96, 128), margin_px=2.0)


def _reference(pix, xy, score_fp, radius, size_hw, max_keypoints):
    """The pre-device host pipeline: lexsort, NumPy merge, truncate, clip."""
    order = np.lexsort((pix[:, 0], pix[:, 1], -score_fp))
    pix, xy, score_fp = pix[order], xy[order].astype(np.float32), score_fp[order]
    if radius > 0:
        keep, xy = merge_positions(xy, radius, size_hw)
        pix, xy, score_fp = pix[keep], xy[keep], score_fp[keep]
    total = len(pix)
    h, w = size_hw
    xy = xy[:max_keypoints].copy()
    np.clip(xy[:, 0], 0, w - 1, out=xy[:, 0])
    np.clip(xy[:, 1], 0, h - 1, out=xy[:, 1])
    return pix[:max_keypoints], xy, score_fp[:max_keypoints], total


def _run_post(
    det: SphereFast, pix: np.ndarray, xy: np.ndarray, score_fp: np.ndarray, max_keypoints: int
):
    """Feed crafted candidates straight to the post-processing kernels of ``det``."""
    ws = det._workspace()
    cfg = det.config.resolved().replace(max_keypoints=max_keypoints)
    ws.ensure_rows(max_keypoints)
    det._write_params(ws.params, cfg, 0, False)
    ws.counters.zero_()
    n = len(pix)
    # put the candidates in band 0's slots, shuffled: the order there must not matter
    perm = np.random.default_rng(0).permutation(n)
    ws.cand_pix.numpy()[:n] = np.stack([pix[:, 0], pix[:, 1], score_fp], axis=1)[perm]
    ws.cand_xy.numpy()[:n] = xy[perm]
    ws.count.numpy()[0] = n
    det._launch_post(ws, n)
    total = int(ws.total.numpy()[0])
    return det._keypoints(ws.rows.numpy(), total, cfg)


@pytest.mark.parametrize("seed", range(6))
def test_crafted_ties_match_the_numpy_merge(seed, lens):
    rng = np.random.default_rng(seed)
    h, w = lens.size_hw
    n = 1500
    pix = np.stack([rng.integers(0, w, n), rng.integers(0, h, n)], axis=1)
    pix = np.unique(pix, axis=0)  # one candidate per pixel, as NMS gives
    rng.shuffle(pix)
    n = len(pix)
    # few distinct scores (many ties), positions near the pixel with exact .5 cases
    score_fp = 256 * rng.integers(21, 30, n) + rng.choice([0, 0, 0, 7], n)
    xy = pix + rng.choice([-1.5, -0.5, 0.0, 0.5, 1.25, 2.5], size=(n, 2))
    xy = xy.astype(np.float32)
    det = SphereFast(lens, ring="circle", rc=3.0, merge=1.3, device="cpu")
    for max_k in (5, 300, 100000):
        got = _run_post(det, pix, xy, score_fp, max_k)
        ref_pix, ref_xy, ref_s, total = _reference(pix, xy, score_fp, 3.9, (h, w), max_k)
        assert 0 < total < n
        assert (got.total, got.truncated) == (total, total > max_k)
        np.testing.assert_array_equal(got.pixels, ref_pix)
        np.testing.assert_array_equal(got.xy, ref_xy)
        np.testing.assert_array_equal(got.scores, (ref_s / 256.0 - 1.0).astype(np.float32))


@pytest.mark.parametrize(
    ("ring", "merge", "shift"),
    [("shape", 1.3, 0.7), ("planar", 1.0, 0.5), ("lens", 2.0, 0.7), ("circle", 0.0, 0.7)],
)
def test_detections_match_the_reference_pipeline(ring, merge, shift, lens, device):
    lut = build_lut(lens, ring=ring)
    det = SphereFast(lens, ring=ring, lut=lut, merge=merge, apex_shift=shift, device=device)
    edge = det.config.resolved().edge  # the ring's default edge test (0 for planar)
    for seed, t, n in ((1, 10, 9), (2, 14, 12)):
        img = smooth_noise(lens.size_hw, seed, blur=1.2)
        pix, xy, score_fp = reference.detect(
            img, lut, t, n, nonmax=True, apex_shift=shift, edge=edge
        )
        kps = det.detect(img, threshold=t, n=n, max_keypoints=400)
        ref_pix, ref_xy, ref_s, total = _reference(
            pix, xy, score_fp, merge * lut.rc, lens.size_hw, 400
        )
        assert kps.total == total > 0
        np.testing.assert_array_equal(kps.pixels, ref_pix)
        np.testing.assert_allclose(kps.xy, ref_xy, atol=1e-4)  # reference shifts in float64
        np.testing.assert_array_equal(kps.scores, (ref_s / 256.0 - 1.0).astype(np.float32))


def test_per_call_n_gives_what_a_new_detector_gives(lens, device):
    img = smooth_noise(lens.size_hw, 4)
    det = SphereFast(lens, device=device)  # ring="auto": shape for n < 12, circle for n >= 12
    for n in (9, 12, 16):
        fresh = SphereFast(lens, n=n, device=device).detect(img)
        got = det.detect(img, n=n)
        assert got.total == fresh.total
        np.testing.assert_array_equal(got.pixels, fresh.pixels)
        np.testing.assert_array_equal(got.xy, fresh.xy)
    assert det.detect(img, n=12).total != det.detect(img, n=9).total


def test_option_sweeps_compile_nothing_and_keep_caches_bounded(lens, device):
    det = SphereFast(lens, device=device)
    img = smooth_noise(lens.size_hw, 5)
    det.detect(img)
    det.detect(img, n=12)
    factories = (score_kernel, nms_kernel, output_kernel)
    kernels = [f.cache_info().currsize for f in factories]
    for t in range(1, 255, 3):
        det.detect(
            img, threshold=t, n=9 + t % 8, merge=(t % 5) / 2, nonmax=t % 2 == 0, edge=t / 255
        )
    assert [f.cache_info().currsize for f in factories] == kernels, "a call made a kernel"
    assert len(det._stages) == len(DetectorConfig().ring_specs()) == 2
    assert len(det._frame_cache) <= 256
    ws = det._workspace()
    # CUDA: one graph per ring (these frames keep the top scores); CPU: none
    assert len(ws.graphs) <= len(det._stages)


def test_per_call_mask_restricts_detections(lens, device):
    img = smooth_noise(lens.size_hw, 6)
    det = SphereFast(lens, device=device)
    full = det.detect(img)
    mask = np.zeros(lens.size_hw, np.uint8)
    mask[:, : lens.size_hw[1] // 2] = 1
    half = det.detect(img, mask=mask)
    assert 0 < len(half) < len(full)
    assert (half.pixels[:, 0] < lens.size_hw[1] // 2).all()
    again = det.detect(img)  # the mask was for one call only
    np.testing.assert_array_equal(again.pixels, full.pixels)


def test_a_model_without_device_unprojection_gets_host_bearings(lens, device):
    class Custom(EquidistantModel):
        """A subclass may change the map: the device does not guess, the host unprojects."""

    custom = Custom.from_fov(190.0, size_hw=lens.size_hw, margin_px=2.0)
    img = smooth_noise(lens.size_hw, 8)
    got = SphereFast(custom, device=device).detect(img)
    assert SphereFast(custom, device=device)._bearing[0] is None
    assert len(got) > 0
    host, _ = custom.unproject(got.xy.astype(np.float64))
    np.testing.assert_array_equal(got.bearings, host.astype(np.float32))
    dev = SphereFast(lens, device=device).detect(img)
    np.testing.assert_array_equal(got.pixels, dev.pixels)
    np.testing.assert_allclose(got.bearings, dev.bearings, atol=2e-6)
