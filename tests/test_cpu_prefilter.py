"""The CPU pre-filter never loses a corner; the CPU's sparse path is bit-identical.

The pre-filter (spherefast_warp.prefilter, which the radial layout runs) may reject a pixel
only where no arc of n ring points can pass the segment test. Every corner the per-pixel
kernel finds must therefore be a candidate, for every ring layout, arc length, threshold
and mask. And the detector must return exactly the same keypoints with and without its
sparse path (``_cpu_prefilter``: native row kernels, or pre-filter and candidate kernel),
with any number of row bands and from frame to frame (the score image is cleared, not
rewritten).
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
import warp as wp
from conftest import assert_same_detections, smooth_noise

from spherefast_warp import EquidistantModel, SphereFast
from spherefast_warp.camera import load
from spherefast_warp.device import init_warp
from spherefast_warp.kernels.fast import longest_run
from spherefast_warp.prefilter import RingPrefilter, best_window, ring_floor_bounds

#: (ring, layout) pairs that cover every layout the kernels know.
RINGS = [
    ("planar", "auto"),  # uniform
    ("circle", "auto"),  # uniform, fractional offsets
    ("shape", "affine"),
    ("lens", "radial"),
    ("constant", "exact"),
]
ALL_CORNERS = {"nonmax": False, "merge": 0.0, "apex_shift": 0.0, "max_keypoints": 1 << 20}


@pytest.fixture(scope="module")
def lens() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, size_hw=(96, 128), margin_px=2.0)


def _blob_mask(shape: tuple[int, int], seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    m = (cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 6) > 0.5).astype(np.uint8)
    return m * np.uint8(rng.integers(1, 255))  # any non-zero value allows detection


def _candidates(det: SphereFast, img, n, t, bands) -> np.ndarray:
    """The pre-filter's candidate image, computed band by band as the detector splits."""
    h, w = det.model.size_hw
    _, stage = det._frame((("n", n),))
    st = det._stages[stage]  # the pre-filter of any layout (the detector runs it for radial)
    pre = RingPrefilter(st.lut, ring_floor_bounds(st.lut, st.ring, st.lut.layout))
    out = np.zeros((h, w + 3), np.uint16)  # rows padded as in the detector
    edges = np.linspace(0, h, bands + 1).round().astype(int)
    for r0, r1 in zip(edges[:-1], edges[1:]):
        pre.candidates(img, out[r0:r1], r0, r1, pre.scratch(r0, r1), threshold=t, n=n)
    assert not out[:, w:].any(), "the row padding must stay clear"
    return out[:, :w]


@pytest.mark.parametrize(("ring", "layout"), RINGS)
def test_every_corner_is_a_candidate(ring, layout, lens):
    """Superset: each corner of the per-pixel kernel passes, for n 9..16, low and high t
    (with and without a per-call mask: the corners inside it must pass too)."""
    det = SphereFast(lens, ring=ring, layout=layout, device="cpu", threads=1, **ALL_CORNERS)
    det._cpu_prefilter = False
    tested = det.lut.mask != 0
    corners_seen, rejected = 0, 0
    for (n, t), seed in zip(itertools.product(range(9, 17), (4, 40)), itertools.count()):
        img = smooth_noise(lens.size_hw, seed, blur=1.0 + 0.5 * (seed % 3))
        mask = _blob_mask(lens.size_hw, seed) if seed % 2 else None
        kps = det.detect(img, mask=mask, threshold=t, n=n)
        cand = _candidates(det, img, n, t, bands=1 + seed % 3) != 0
        x, y = kps.pixels[:, 0], kps.pixels[:, 1]
        assert cand[y, x].all(), f"n={n} t={t}: {np.count_nonzero(~cand[y, x])} corners lost"
        assert not (cand & ~tested).any(), "a pixel outside the ring table became a candidate"
        corners_seen += len(kps)
        rejected += int(np.count_nonzero(tested & ~cand))
    assert corners_seen > 100, "the images should hold plenty of corners"
    assert rejected > 0, "the pre-filter should reject some pixels"


@pytest.mark.parametrize("n", [9, 12])
def test_real_frame_corners_are_candidates(n, shared_datasets):
    folder = shared_datasets / "jingdongzhang-fisheye-752x480"
    model = load(folder / "calib_results.txt")
    img = cv2.imread(str(folder / "images" / "m2.jpg"), cv2.IMREAD_GRAYSCALE)
    det = SphereFast(model, device="cpu", threads=2, n=n, **ALL_CORNERS)
    det._cpu_prefilter = False
    for t in (8, 20, 60):
        kps = det.detect(img, threshold=t)
        cand = _candidates(det, img, n, t, bands=2) != 0
        assert len(kps) > 0
        assert cand[kps.pixels[:, 1], kps.pixels[:, 0]].all()
        assert np.count_nonzero(cand) < det.lut.mask.sum()


@pytest.mark.parametrize(("ring", "layout"), RINGS)
@pytest.mark.parametrize("threads", [1, 2, 3])
def test_detections_identical_with_and_without_prefilter(ring, layout, threads, lens):
    rng = np.random.default_rng(threads)
    det = SphereFast(lens, ring=ring, layout=layout, device="cpu", threads=threads)
    found = 0
    for seed in range(6):
        img = smooth_noise(lens.size_hw, 100 + seed, blur=float(rng.uniform(0.8, 2.5)))
        mask = _blob_mask(lens.size_hw, seed) if seed % 3 == 0 else None
        opts = {
            "threshold": int(rng.integers(3, 50)),
            "n": int(rng.integers(9, 17)),
            "nonmax": bool(seed % 4),
            "merge": float(rng.choice([0.0, 1.3])),
        }
        det._cpu_prefilter = False
        ref = det.detect(img, mask=mask, **opts)
        det._cpu_prefilter = True
        assert_same_detections(det.detect(img, mask=mask, **opts), ref)
        found += len(ref)
    assert found > 50


def test_frames_do_not_leak_into_each_other(lens):
    """The sparse path clears what it wrote: a frame's corners are those of a fresh detector,
    whatever ran before, including the other ring stage of ``ring="auto"``."""
    det = SphereFast(lens, device="cpu", threads=2)
    frames = [smooth_noise(lens.size_hw, s, blur=1.2) for s in range(3)]
    calls = [(0, 9, 10), (1, 12, 5), (2, 9, 30), (0, 9, 10), (1, 16, 3), (0, 12, 5)]
    for i, n, t in calls:
        fresh = SphereFast(lens, device="cpu", threads=2)
        assert_same_detections(
            det.detect(frames[i], threshold=t, n=n), fresh.detect(frames[i], threshold=t, n=n)
        )


def _longest_run_scan(m: int) -> int:
    """The definition, literally (the kernel's previous loop)."""
    if m == 0xFFFF:
        return -1
    best_len, best_start = 0, 0
    for j in range(16):
        if (m >> j) & 1 and not (m >> ((j + 15) & 15)) & 1:
            length = 0
            while length < 16 and (m >> ((j + length) & 15)) & 1:
                length += 1
            if length > best_len:
                best_len, best_start = length, j
    return 2 * best_start + best_len - 1


@wp.kernel
def _longest_runs(out: wp.array(dtype=wp.int32)):
    m = wp.tid()
    out[m] = longest_run(m)


def test_longest_run_matches_the_definition_for_every_mask():
    init_warp()
    out = wp.zeros(1 << 16, dtype=wp.int32, device="cpu")
    wp.launch(_longest_runs, dim=1 << 16, inputs=[out], device="cpu")
    expected = np.array([_longest_run_scan(m) for m in range(1 << 16)])
    np.testing.assert_array_equal(out.numpy(), expected)


@pytest.mark.parametrize(("k", "m"), [(4, 2), (4, 3), (4, 4), *[(8, m) for m in range(4, 9)]])
def test_best_window_network_is_the_max_of_window_minima(k, m):
    from spherefast_warp.prefilter import Scratch, _Pool

    rng = np.random.default_rng(k * 10 + m)
    x = [rng.integers(0, 256, (7, 9, 2), dtype=np.uint8) for _ in range(k)]
    scratch = Scratch.__new__(Scratch)
    scratch.plane_shape, scratch.planes = (7, 9, 2), []
    pool = _Pool(scratch, (7, 9))
    stack = np.stack(x)
    windows = [np.min(stack[[(s + i) % k for i in range(m)]], axis=0) for s in range(k)]
    np.testing.assert_array_equal(
        best_window(x, m, cv2.min, cv2.max, pool), np.max(windows, axis=0)
    )
    windows = [np.max(stack[[(s + i) % k for i in range(m)]], axis=0) for s in range(k)]
    np.testing.assert_array_equal(
        best_window(x, m, cv2.max, cv2.min, pool), np.min(windows, axis=0)
    )


def test_bounds_of_a_table_that_tests_nothing_are_refused(lens):
    from spherefast_warp import build_lut
    from spherefast_warp.errors import ParameterError
    from spherefast_warp.prefilter import ring_floor_bounds

    lut = build_lut(lens, ring="planar", mask=np.zeros(lens.size_hw, np.uint8), cache=False)
    with pytest.raises(ParameterError, match="tests no pixel"):
        ring_floor_bounds(lut, None, lut.layout)
