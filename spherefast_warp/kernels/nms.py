"""3x3 non-maximum suppression and compaction of surviving corners.

Suppression is OpenCV's: a corner survives when its score is strictly greater than all
8 neighbours' (non-corners count as 0), so equal-score plateaus vanish as in OpenCV.
Survivors are appended through an atomic counter; the buffer holds every possible
survivor (with NMS no two are adjacent), and ordering is made deterministic on the host.
"""

from __future__ import annotations

import warp as wp

from .sampling import ring_offset


@wp.kernel(enable_backward=False)
def nms_compact(
    scores: wp.array2d(dtype=wp.int32),
    arcs: wp.array2d(dtype=wp.int32),
    lut: wp.array2d(dtype=wp.int32),
    per_pixel: int,
    nonmax: int,
    apex_shift: float,
    row0: int,
    count: wp.array(dtype=wp.int32),
    out_int: wp.array2d(dtype=wp.int32),
    out_xy: wp.array2d(dtype=wp.float32),
):
    """Keep local maxima; write (x, y, score_fp) and the apex-shifted position (x, y).

    The apex shift moves a corner from its pixel towards the ring point in the middle of
    its passing arc by ``apex_shift`` times that point's offset: FAST fires beside a
    corner's apex, on the side opposite the arc.
    """
    i, x = wp.tid()
    y = row0 + i
    s = scores[y, x]
    if s <= 0:
        return
    h = scores.shape[0]
    w = scores.shape[1]
    if nonmax != 0:
        for dy in range(-1, 2):
            for dx in range(-1, 2):
                yy = y + dy
                xx = x + dx
                if (dx != 0 or dy != 0) and yy >= 0 and yy < h and xx >= 0 and xx < w:
                    if scores[yy, xx] >= s:
                        return
    slot = wp.atomic_add(count, 0, 1)
    if slot >= out_int.shape[0]:
        return
    out_int[slot, 0] = x
    out_int[slot, 1] = y
    out_int[slot, 2] = s
    fx = float(x)
    fy = float(y)
    arc = arcs[y, x]
    if apex_shift != 0.0 and arc >= 0:
        p = 0
        if per_pixel != 0:
            p = y * w + x
        k0 = (arc >> 1) & 15
        k1 = k0
        if (arc & 1) == 1:
            k1 = (k0 + 1) & 15
        off = 0.5 * (ring_offset(lut[p, k0]) + ring_offset(lut[p, k1]))
        fx = fx + apex_shift * off[0]
        fy = fy + apex_shift * off[1]
    out_xy[slot, 0] = fx
    out_xy[slot, 1] = fy
