"""The native row kernels (kernels/native_rows.py) find exactly the per-pixel kernel's corners.

The native loops read the image in blocks of 16 lanes, with byte-level conservative
pre-tests and several sampling paths (one integer offset per block, two, or one lane at a
time; the row's last columns one pixel at a time). Every path must give the per-pixel
Warp kernel's corners, scores, arc masks and positions bit for bit, whatever the image
width (tails), the ring layout, arc length, threshold, masks and row bands.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import assert_same_detections, smooth_noise

from spherefast_warp import EquidistantModel, SphereFast
from spherefast_warp.camera import KannalaBrandtModel
from spherefast_warp.kernels.native_rows import BLOCK, NATIVE_LAYOUTS, block_offsets
from spherefast_warp.ring.fixed_point import affine_offsets, unpack_offsets

#: (ring, layout) pairs of every layout the native kernel reads.
RINGS = [("planar", "auto"), ("circle", "auto"), ("shape", "affine"), ("constant", "exact")]
RAW = {"nonmax": False, "merge": 0.0, "apex_shift": 0.0, "max_keypoints": 1 << 20}


def _pair(det: SphereFast, img, mask=None, **opts):
    det._cpu_prefilter = False
    ref = det.detect(img, mask=mask, **opts)
    det._cpu_prefilter = True
    return det.detect(img, mask=mask, **opts), ref


@pytest.mark.parametrize(("ring", "layout"), RINGS)
@pytest.mark.parametrize("size_hw", [(90, 131), (64, 21), (40, 160)])
def test_every_width_layout_and_option_matches_the_per_pixel_kernel(ring, layout, size_hw):
    """Widths with a tail (131 = 8 blocks + 3), one block (21), whole blocks (160); the
    image circle touches the frame (margin 0), so rings reach the image border."""
    lens = EquidistantModel.from_fov(200.0, size_hw=size_hw, margin_px=0.0)
    rng = np.random.default_rng(size_hw[1])
    found = 0
    for threads in (1, 2):
        det = SphereFast(lens, ring=ring, layout=layout, device="cpu", threads=threads, **RAW)
        assert det.lut.layout in NATIVE_LAYOUTS and det._cpu_stage(0)[0] is None
        for seed in range(5):
            img = smooth_noise(size_hw, 10 * seed + threads, blur=float(rng.uniform(0.7, 2.0)))
            mask = (rng.random(size_hw) > 0.3).astype(np.uint8) if seed % 2 else None
            opts = {"threshold": int(rng.choice([1, 6, 25, 90])), "n": int(rng.integers(9, 17))}
            new, ref = _pair(det, img, mask, **opts)
            assert_same_detections(new, ref)
            found += len(ref)
        det.close()
    assert found > 100, "the images should hold plenty of corners"


@pytest.mark.parametrize("n", [9, 12, 16])
def test_kept_keypoints_match_on_a_strong_lens(n):
    """The default detector (NMS, merge, apex shift) on a Kannala-Brandt lens whose ring
    shapes change fast across the image: blocks of mixed integer offsets."""
    kb = KannalaBrandtModel(
        fx=55.0, fy=55.0, cx=99.5, cy=74.5, k=(0.08, -0.02, 0.0, 0.0), size_hw=(150, 200)
    )
    img = smooth_noise(kb.size_hw, n, blur=1.1)
    for ring in ("shape", "circle"):
        det = SphereFast(kb, ring=ring, n=n, device="cpu", threads=2)
        for t in (5, 20):
            new, ref = _pair(det, img, threshold=t)
            assert_same_detections(new, ref)
            assert len(ref) > 0


def test_extreme_thresholds_and_flat_images():
    lens = EquidistantModel.from_fov(190.0, size_hw=(70, 100), margin_px=1.0)
    det = SphereFast(lens, ring="planar", device="cpu", threads=1, **RAW)
    flat = np.full(lens.size_hw, 128, np.uint8)
    assert len(det.detect(flat, threshold=1)) == 0
    for t in (1, 254):  # the byte pre-test saturates at 0 and 255
        img = smooth_noise(lens.size_hw, t, blur=0.7)
        new, ref = _pair(det, img, threshold=t)
        assert_same_detections(new, ref)
    # a black-and-white checkerboard: every sample at the extremes of the range
    yy, xx = np.mgrid[: lens.size_hw[0], : lens.size_hw[1]]
    board = np.where(((yy // 5) + (xx // 5)) % 2 == 0, 0, 255).astype(np.uint8)
    new, ref = _pair(det, board, threshold=100)
    assert_same_detections(new, ref)
    assert len(ref) > 0


@pytest.mark.parametrize("layout", ["affine", "exact"])
def test_block_offsets_hold_shared_integer_offsets_only(layout):
    lens = EquidistantModel.from_fov(190.0, size_hw=(48, 70), margin_px=1.0)
    det = SphereFast(
        lens, ring="shape" if layout == "affine" else "constant", layout=layout, device="cpu"
    )
    lut = det.lut
    h, w = lut.size_hw
    table = block_offsets(lut.packed, lut.mask, layout)
    nb = w // BLOCK
    assert table.shape == (h, nb, 32) and table.dtype == np.int8
    q = affine_offsets(lut.packed) if layout == "affine" else unpack_offsets(lut.packed)
    q = (q >> 8).reshape(h, w, 32)  # (dx, dy) of the 16 points
    tested = lut.mask != 0
    shared = mixed = 0
    for y in range(h):
        for b in range(nb):
            lanes = slice(b * BLOCK, (b + 1) * BLOCK)
            t = tested[y, lanes]
            for j in range(32):
                values = np.unique(q[y, lanes, j][t])
                if len(values) == 1 and -128 < values[0] < 128:
                    assert table[y, b, j] == values[0]
                    shared += 1
                else:
                    assert table[y, b, j] == -128
                    mixed += int(len(values) > 1)
    assert shared > 0 and mixed > 0, "this lens should give both kinds of blocks"
