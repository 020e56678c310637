"""The merge of duplicate detections after the apex shift, on the device.

The rule (see :mod:`spherefast_warp.detector`): with detections ordered best first
(score descending, then row, then column of the pixel that fired), a detection is dropped
when a better one lies within the merge radius of its shifted position, and each survivor
moves to the mean of itself and every worse detection within the radius. Distances are
between positions rounded to the pixel grid (half to even) and clipped to the image.

The rule needs no sorted list: "better" is a comparison of (score, row, column), so each
detection decides for itself. Neighbours are found through a grid of ``cell`` px cells
over the rounded positions (count, exclusive scan, scatter), and a detection looks at the
cells within ``merge_reach`` of its own. Sums are in float64: a float32 position has at
most 24 significant bits, so the sum of a few is exact in any order and the mean is the
same IEEE value as NumPy's.
"""

from __future__ import annotations

import warp as wp

from .frame import FrameParams, candidate


@wp.func
def better(a: wp.vec3i, b: wp.vec3i) -> bool:
    """True when detection ``a`` (x, y, score) comes before ``b`` in the output order."""
    if a[2] != b[2]:
        return a[2] > b[2]
    if a[1] != b[1]:
        return a[1] < b[1]
    return a[0] < b[0]


@wp.func
def rounded(p: wp.vec2, w: int, h: int) -> wp.vec2i:
    """A position rounded half to even (as NumPy's rint) and clipped to the image."""
    x = wp.clamp(int(wp.rint(p[0])), 0, w - 1)
    y = wp.clamp(int(wp.rint(p[1])), 0, h - 1)
    return wp.vec2i(x, y)


@wp.kernel(enable_backward=False)
def cell_count(
    params: wp.array(dtype=FrameParams),
    base: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    cand_xy: wp.array(dtype=wp.vec2),
    size_wh: wp.vec2i,
    cell: int,
    grid_w: int,
    stride: int,
    cand_cell: wp.array(dtype=wp.int32),
    cand_round: wp.array(dtype=wp.vec2i),
    cells: wp.array(dtype=wp.int32),
):
    """Round each detection's position and count it into its grid cell."""
    if params[0].merge_r2 < 0:
        return
    t = wp.tid()
    while True:
        g = candidate(t, base, count)
        if g < 0:
            break
        r = rounded(cand_xy[g], size_wh[0], size_wh[1])
        c = (r[1] // cell) * grid_w + r[0] // cell
        cand_round[g] = r
        cand_cell[g] = c
        wp.atomic_add(cells, c, 1)
        t += stride


@wp.kernel(enable_backward=False)
def cell_fill(
    params: wp.array(dtype=FrameParams),
    base: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    cand_pix: wp.array(dtype=wp.vec3i),
    cand_xy: wp.array(dtype=wp.vec2),
    cand_cell: wp.array(dtype=wp.int32),
    cand_round: wp.array(dtype=wp.vec2i),
    cell_start: wp.array(dtype=wp.int32),
    stride: int,
    cursor: wp.array(dtype=wp.int32),
    items: wp.array(dtype=wp.int32),
    items_pix: wp.array(dtype=wp.vec3i),
    items_xy: wp.array(dtype=wp.vec2),
    items_round: wp.array(dtype=wp.vec2i),
):
    """List each cell's detections at ``items[cell_start[c] ..]`` (in any order), with
    copies of their data in the same order: the merge then reads the neighbours of a row
    of cells as one contiguous range."""
    if params[0].merge_r2 < 0:
        return
    t = wp.tid()
    while True:
        g = candidate(t, base, count)
        if g < 0:
            break
        c = cand_cell[g]
        slot = cell_start[c] + wp.atomic_add(cursor, c, 1)
        items[slot] = g
        items_pix[slot] = cand_pix[g]
        items_xy[slot] = cand_xy[g]
        items_round[slot] = cand_round[g]
        t += stride


@wp.kernel(enable_backward=False)
def merge(
    params: wp.array(dtype=FrameParams),
    base: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    cand_pix: wp.array(dtype=wp.vec3i),
    cand_xy: wp.array(dtype=wp.vec2),
    cand_cell: wp.array(dtype=wp.int32),
    cand_round: wp.array(dtype=wp.vec2i),
    cells: wp.array(dtype=wp.int32),
    cell_start: wp.array(dtype=wp.int32),
    items: wp.array(dtype=wp.int32),
    items_pix: wp.array(dtype=wp.vec3i),
    items_xy: wp.array(dtype=wp.vec2),
    items_round: wp.array(dtype=wp.vec2i),
    grid_wh: wp.vec2i,
    stride: int,
    merged_xy: wp.array(dtype=wp.vec2),
    keep: wp.array(dtype=wp.int32),
    bins: wp.array(dtype=wp.int32),
    total: wp.array(dtype=wp.int32),
):
    """Decide each detection (kept or merged away), place survivors, count them per
    score bin for the ordering (see :mod:`spherefast_warp.kernels.order`)."""
    fp = params[0]
    t = wp.tid()
    while True:
        g = candidate(t, base, count)
        if g < 0:
            break
        t += stride
        me = cand_pix[g]
        pos = cand_xy[g]
        kept = bool(True)  # noqa: UP018 - a dynamic variable: the loop below assigns it
        if fp.merge_r2 >= 0:
            c = cand_cell[g]
            cx = c % grid_wh[0]
            cy = c // grid_wh[0]
            sx = wp.float64(pos[0])
            sy = wp.float64(pos[1])
            n = wp.float64(1.0)
            x0 = wp.max(cx - fp.merge_reach, 0)
            x1 = wp.min(cx + fp.merge_reach, grid_wh[0] - 1)
            y1 = wp.min(cy + fp.merge_reach, grid_wh[1] - 1)
            r = cand_round[g]
            yy = wp.max(cy - fp.merge_reach, 0)
            while yy <= y1 and kept:
                # the cells x0..x1 of a row are consecutive, so are their items
                k0 = yy * grid_wh[0] + x0
                k1 = yy * grid_wh[0] + x1
                i = cell_start[k0]
                end = cell_start[k1] + cells[k1]
                while i < end and kept:
                    re = items_round[i]
                    dx = re[0] - r[0]
                    dy = re[1] - r[1]
                    if dx * dx + dy * dy <= fp.merge_r2 and items[i] != g:
                        if better(items_pix[i], me):
                            kept = False
                        else:
                            other = items_xy[i]
                            sx += wp.float64(other[0])
                            sy += wp.float64(other[1])
                            n += wp.float64(1.0)
                    i += 1
                yy += 1
            pos = wp.vec2(wp.float32(sx / n), wp.float32(sy / n))
        if kept:
            keep[g] = 1
            merged_xy[g] = pos
            wp.atomic_add(bins, score_bin(me[2]), 1)
            wp.atomic_add(total, 0, 1)
        else:
            keep[g] = 0


#: Score bins of the ordering: 4 score units (of 1/256) each, best first.
SCORE_BINS = 16384


@wp.func
def score_bin(score: int) -> int:
    """Bin of a score, best first: bin 0 holds the highest scores."""
    return (65535 - score) >> 2
