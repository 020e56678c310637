"""3x3 non-maximum suppression and compaction of surviving corners.

Suppression is OpenCV's: a corner survives when its score is strictly greater than all
8 neighbours' (non-corners count as 0), so equal-score plateaus vanish as in OpenCV.
Survivors are appended through an atomic counter; the buffer holds every possible
survivor (with NMS no two are adjacent), and ordering is made deterministic on the host.
Like the score kernel, a thread scans ``span`` pixels of a row.
"""

from __future__ import annotations

import functools

import warp as wp

from .segment_test import LAYOUTS, longest_run, ring_point, ring_words


@functools.cache
def nms_kernel(layout: str) -> wp.Kernel:
    """Keep local maxima; write (x, y, score_fp) and the apex-shifted position (x, y).

    The apex shift moves a corner from its pixel towards the ring point in the middle of
    its passing arc by ``apex_shift`` times that point's offset: FAST fires beside a
    corner's apex, on the side opposite the arc.
    """
    mode = LAYOUTS[layout]

    @wp.kernel(enable_backward=False, module="unique")
    def nms_compact(
        scores: wp.array2d(dtype=wp.int32),
        arcs: wp.array2d(dtype=wp.int32),
        lut: wp.array2d(dtype=wp.int32),
        table: wp.array2d(dtype=wp.float32),
        frame: wp.array(dtype=wp.float32),
        nonmax: int,
        apex_shift: float,
        row0: int,
        span: int,
        count: wp.array(dtype=wp.int32),
        out_int: wp.array2d(dtype=wp.int32),
        out_xy: wp.array2d(dtype=wp.float32),
    ):
        i, j = wp.tid()
        y = row0 + i
        h = scores.shape[0]
        w = scores.shape[1]
        xa = j * span
        xb = wp.min(xa + span, w)
        for x in range(xa, xb):
            s = scores[y, x]
            if s <= 0:
                continue
            keep = True
            if nonmax != 0:
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        yy = y + dy
                        xx = x + dx
                        if (dx != 0 or dy != 0) and yy >= 0 and yy < h and xx >= 0 and xx < w:
                            if scores[yy, xx] >= s:
                                keep = False
            if not keep:
                continue
            slot = wp.atomic_add(count, 0, 1)
            if slot >= out_int.shape[0]:
                continue
            out_int[slot, 0] = x
            out_int[slot, 1] = y
            out_int[slot, 2] = s
            fx = float(x)
            fy = float(y)
            arc = wp.int32(-1)
            if apex_shift != 0.0:
                arc = longest_run(arcs[y, x])
            if arc >= 0:
                words = ring_words(mode, lut, table, frame, x, y, w)
                p = words[0]
                t = words[1]
                m0 = words[2]
                m1 = words[3]
                k0 = (arc >> 1) & 15
                k1 = k0
                if (arc & 1) == 1:
                    k1 = (k0 + 1) & 15
                a = ring_point(mode, lut, p, t, m0, m1, k0)
                b = ring_point(mode, lut, p, t, m0, m1, k1)
                fx = fx + apex_shift * (0.5 * float(a[0] + b[0]) / 256.0)
                fy = fy + apex_shift * (0.5 * float(a[1] + b[1]) / 256.0)
            out_xy[slot, 0] = fx
            out_xy[slot, 1] = fy

    return nms_compact
