"""3x3 non-maximum suppression, apex shift and compaction of surviving corners.

Suppression is OpenCV's: a corner survives when its score is strictly greater than all
8 neighbours' (non-corners count as 0), so equal-score plateaus vanish as in OpenCV.
Survivors that pass the edge-response test (:mod:`~spherefast_warp.kernels.edge`; off
when the frame's ``edge_k`` is 0) are appended to their row band's slots of the candidate
list (see :mod:`spherefast_warp.kernels.frame`); their order there is arbitrary: every
later step orders by (score, row, column), never by slot. Like the score kernel, a thread scans
``span`` pixels of a row.
"""

from __future__ import annotations

import functools

import warp as wp

from .edge import edge_keeps
from .fast import longest_run
from .frame import FrameParams
from .sampling import LAYOUTS, RingTable, ring_point, ring_words


@wp.func
def is_local_max(scores: wp.array2d(dtype=wp.int32), x: int, y: int, s: int) -> bool:
    """True when ``s`` is strictly greater than the score of each of the 8 neighbours."""
    h = scores.shape[0]
    w = scores.shape[1]
    for dy in range(-1, 2):
        for dx in range(-1, 2):
            yy = y + dy
            xx = x + dx
            if (dx != 0 or dy != 0) and yy >= 0 and yy < h and xx >= 0 and xx < w:
                if scores[yy, xx] >= s:
                    return False
    return True


@wp.func
def apex_xy(
    layout: int, ring: RingTable, x: int, y: int, w: int, arc_mask: int, shift: float
) -> wp.vec2:
    """Pixel (x, y) moved by ``shift`` times the offset of the ring point in the middle of
    the longest run of ``arc_mask``: FAST fires beside a corner's apex, on the side opposite
    the arc (used by both NMS kernels)."""
    pos = wp.vec2(float(x), float(y))
    arc = wp.int32(-1)
    if shift != 0.0:
        arc = longest_run(arc_mask)
    if arc >= 0:
        words = ring_words(layout, ring, x, y, w)
        k0 = (arc >> 1) & 15
        k1 = k0
        if (arc & 1) == 1:
            k1 = (k0 + 1) & 15
        a = ring_point(layout, ring, words, k0)
        b = ring_point(layout, ring, words, k1)
        pos = wp.vec2(
            pos[0] + shift * (0.5 * float(a[0] + b[0]) / 256.0),
            pos[1] + shift * (0.5 * float(a[1] + b[1]) / 256.0),
        )
    return pos


@functools.cache
def nms_kernel(layout: str) -> wp.Kernel:
    """Keep local maxima that pass the edge test; append (x, y, score) and the
    apex-shifted position (x, y).

    The apex shift moves a corner from its pixel towards the ring point in the middle of
    its passing arc by ``apex_shift`` times that point's offset: FAST fires beside a
    corner's apex, on the side opposite the arc.
    """
    mode = LAYOUTS[layout]

    @wp.kernel(enable_backward=False, module="unique")
    def nms_compact(
        img: wp.array2d(dtype=wp.uint8),
        scores: wp.array2d(dtype=wp.int32),
        arcs: wp.array2d(dtype=wp.int32),
        ring: RingTable,
        params: wp.array(dtype=FrameParams),
        row0: int,
        span: int,
        band: int,
        base: wp.array(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        cand_pix: wp.array(dtype=wp.vec3i),
        cand_xy: wp.array(dtype=wp.vec2),
    ):
        i, j = wp.tid()
        y = row0 + i
        w = scores.shape[1]
        fp = params[0]
        limit = cand_pix.shape[0]
        if band + 1 < base.shape[0]:
            limit = base[band + 1]
        for x in range(j * span, wp.min(j * span + span, w)):
            s = scores[y, x]
            if s <= 0:
                continue
            if fp.nonmax != 0 and not is_local_max(scores, x, y, s):
                continue
            if not edge_keeps(wp.static(mode), ring, img, x, y, fp.edge_k):
                continue
            slot = base[band] + wp.atomic_add(count, band, 1)
            if slot >= limit:
                continue  # cannot happen: a band's slots hold all of its pixels
            cand_pix[slot] = wp.vec3i(x, y, s)
            cand_xy[slot] = apex_xy(wp.static(mode), ring, x, y, w, arcs[y, x], fp.apex_shift)

    return nms_compact
