"""The CPU path's sparse kernels: work on a list of corners instead of every pixel.

On the CPU the native row kernels (:mod:`~spherefast_warp.kernels.native_rows`) or, for
the radial layout, a host pre-filter (:mod:`spherefast_warp.prefilter`) with
:func:`~spherefast_warp.kernels.fast.candidate_score_kernel` write the corners' scores
into an otherwise all-zero score image and list the corners. The kernels
here finish the frame from the list alone: the 3x3 NMS and apex shift of
:mod:`~spherefast_warp.kernels.nms` (the same suppression, the same output slots; no
scan of every pixel), and the reset of the written scores, so the image is all zero for
the next frame. The edge test (:mod:`~spherefast_warp.kernels.edge`) runs on the NMS
survivors of either path. One more kernel, run once per ring, bounds the ring's integer
sample positions for the pre-filter.
"""

from __future__ import annotations

import functools

import warp as wp

from .edge import edge_keeps
from .frame import FrameParams
from .nms import apex_xy, is_local_max
from .sampling import LAYOUTS, RingTable, ring_point, ring_words, vec16i


@functools.cache
def corner_nms_kernel(layout: str) -> wp.Kernel:
    """3x3 NMS, the edge test and the apex shift over one band's corner list (one thread
    walks it all).

    Survivors go to the band's slots of the candidate arrays exactly as
    :func:`~spherefast_warp.kernels.nms.nms_kernel` writes them: the post-processing
    cannot tell which kernel ran.
    """
    mode = LAYOUTS[layout]

    @wp.kernel(enable_backward=False, module="unique")
    def nms_corner_list(
        img: wp.array2d(dtype=wp.uint8),
        scores: wp.array2d(dtype=wp.int32),
        corners: wp.array(dtype=wp.vec2i),
        found: wp.array(dtype=wp.int32),
        ring: RingTable,
        params: wp.array(dtype=FrameParams),
        band: int,
        base: wp.array(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        cand_pix: wp.array(dtype=wp.vec3i),
        cand_xy: wp.array(dtype=wp.vec2),
    ):
        w = scores.shape[1]
        fp = params[0]
        start = base[band]
        kept = wp.int32(0)
        for i in range(found[0]):
            p = corners[i][0]
            y = p // w
            x = p - y * w
            s = scores[y, x]
            if fp.nonmax != 0 and not is_local_max(scores, x, y, s):
                continue
            if not edge_keeps(wp.static(mode), ring, img, x, y, fp.edge_k):
                continue
            cand_pix[start + kept] = wp.vec3i(x, y, s)
            cand_xy[start + kept] = apex_xy(
                wp.static(mode), ring, x, y, w, corners[i][1], fp.apex_shift
            )
            kept += 1
        count[band] = kept

    return nms_corner_list


@wp.kernel(enable_backward=False, module="unique")
def clear_scores(
    corners: wp.array(dtype=wp.vec2i),
    found: wp.array(dtype=wp.int32),
    scores: wp.array(dtype=wp.int32),
):
    """Zero the scores of one band's listed corners (``scores``: the flat score image)."""
    for i in range(found[0]):
        scores[corners[i][0]] = 0


@functools.cache
def floor_bounds_kernel(layout: str) -> wp.Kernel:
    """Per row, the range of every ring point's integer sample position over tested pixels.

    Thread ``y`` writes ``bounds[y, k] = (min dx, max dx, min dy, max dy)`` of
    ``floor(offset_k)`` over the pixels of row ``y`` with a non-zero ``mask``, computed by
    the kernels' own ring arithmetic (so the radial layout's in-kernel float rings are
    bounded exactly); rows without a tested pixel keep the sentinel the caller filled in.
    """
    mode = LAYOUTS[layout]

    @wp.kernel(enable_backward=False, module="unique")
    def ring_floor_bounds(
        mask: wp.array2d(dtype=wp.uint8), ring: RingTable, bounds: wp.array3d(dtype=wp.int32)
    ):
        y = wp.tid()
        w = mask.shape[1]
        x_lo = vec16i()
        x_hi = vec16i()
        y_lo = vec16i()
        y_hi = vec16i()
        for k in range(16):
            x_lo[k] = bounds[y, k, 0]
            x_hi[k] = bounds[y, k, 1]
            y_lo[k] = bounds[y, k, 2]
            y_hi[k] = bounds[y, k, 3]
        for x in range(w):
            if mask[y, x] == wp.uint8(0):
                continue
            words = ring_words(wp.static(mode), ring, x, y, w)
            for k in range(16):
                q = ring_point(wp.static(mode), ring, words, k)
                x_lo[k] = wp.min(x_lo[k], q[0] >> 8)
                x_hi[k] = wp.max(x_hi[k], q[0] >> 8)
                y_lo[k] = wp.min(y_lo[k], q[1] >> 8)
                y_hi[k] = wp.max(y_hi[k], q[1] >> 8)
        for k in range(16):
            bounds[y, k, 0] = x_lo[k]
            bounds[y, k, 1] = x_hi[k]
            bounds[y, k, 2] = y_lo[k]
            bounds[y, k, 3] = y_hi[k]

    return ring_floor_bounds
