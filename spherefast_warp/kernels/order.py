"""Deterministic order, truncation, clipping and the output rows, on the device.

Survivors of the merge are counted per score bin (best first, see
:func:`~spherefast_warp.kernels.merge.score_bin`); an exclusive scan gives each bin's first
rank, and a detection's rank is that plus the number of detections of its bin that come
before it (same score: row, then column). A bin holds one score value, so ties are the
only comparisons (rare for interpolated rings; the integer scores of "planar" tie more);
no sort, and the work follows the number of detections, not the image. Detections ranked
below ``max_keypoints`` write their output row at their rank:

    x, y (clipped to the image), bx, by, bz (unit bearing, OpenCV camera frame),
    score (intensity units), pixel x, pixel y

so the host downloads exactly ``min(total, max_keypoints)`` rows.

With ``spread="grid"`` or ``"sphere"`` and more survivors than ``max_keypoints``, the
kernels of :mod:`~spherefast_warp.kernels.spread` choose which survivors are kept
(``sel``) and count them per score bin (``sel_start``: the exclusive scan); the output
ranks only those among themselves, so they too come best score first. Otherwise ``sel``
and ``sel_start`` are not read and the output is ``spread="top"``'s.
"""

import functools
from collections.abc import Callable

import warp as wp

from .frame import FrameParams, candidate
from .merge import better, score_bin
from .spread import SpreadParams, active

#: Floats per output row (see the module docstring).
ROW = 8


@wp.kernel(enable_backward=False)
def bin_fill(
    base: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    cand_pix: wp.array(dtype=wp.vec3i),
    keep: wp.array(dtype=wp.int32),
    bin_start: wp.array(dtype=wp.int32),
    stride: int,
    cursor: wp.array(dtype=wp.int32),
    items: wp.array(dtype=wp.int32),
):
    """List each score bin's survivors at ``items[bin_start[b] ..]`` (in any order)."""
    t = wp.tid()
    while True:
        g = candidate(t, base, count)
        if g < 0:
            break
        t += stride
        if keep[g] != 0:
            b = score_bin(cand_pix[g][2])
            items[bin_start[b] + wp.atomic_add(cursor, b, 1)] = g


@functools.cache
def output_kernel(bearing: Callable | None) -> wp.Kernel:
    """The ranking and output kernel; ``bearing`` is the model's device unprojection
    (a ``wp.func`` of (params, x, y) -> vec3), or None to leave bearings to the host."""

    @wp.kernel(enable_backward=False, module="unique")
    def write_rows(
        params: wp.array(dtype=FrameParams),
        base: wp.array(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        cand_pix: wp.array(dtype=wp.vec3i),
        merged_xy: wp.array(dtype=wp.vec2),
        keep: wp.array(dtype=wp.int32),
        bins: wp.array(dtype=wp.int32),
        bin_start: wp.array(dtype=wp.int32),
        items: wp.array(dtype=wp.int32),
        spread: wp.array(dtype=SpreadParams),
        total: wp.array(dtype=wp.int32),
        sel: wp.array(dtype=wp.int32),
        sel_start: wp.array(dtype=wp.int32),
        size_wh: wp.vec2i,
        model: wp.array(dtype=wp.float64),
        stride: int,
        rows: wp.array2d(dtype=wp.float32),
    ):
        limit = params[0].max_keypoints
        spreading = active(spread[0], params[0], total[0])
        t = wp.tid()
        while True:
            g = candidate(t, base, count)
            if g < 0:
                break
            t += stride
            if keep[g] == 0:
                continue
            me = cand_pix[g]
            b = score_bin(me[2])
            rank = bin_start[b]
            if spreading:
                if sel[g] == 0:
                    continue
                rank = sel_start[b]
                for i in range(bin_start[b], bin_start[b] + bins[b]):
                    h = items[i]
                    if sel[h] != 0 and better(cand_pix[h], me):
                        rank += 1
            else:
                for i in range(bin_start[b], bin_start[b] + bins[b]):
                    if better(cand_pix[items[i]], me):
                        rank += 1
            if rank >= limit:
                continue
            p = merged_xy[g]
            x = wp.clamp(p[0], 0.0, float(size_wh[0] - 1))
            y = wp.clamp(p[1], 0.0, float(size_wh[1] - 1))
            rows[rank, 0] = x
            rows[rank, 1] = y
            if wp.static(bearing is not None):
                v = wp.static(bearing)(model, x, y)
                rows[rank, 2] = v[0]
                rows[rank, 3] = v[1]
                rows[rank, 4] = v[2]
            rows[rank, 5] = float(me[2]) / 256.0 - 1.0
            rows[rank, 6] = float(me[0])
            rows[rank, 7] = float(me[1])

    return write_rows
