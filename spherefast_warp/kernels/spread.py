"""Even spread of the ``max_keypoints`` budget over cells, on the device.

With ``spread="grid"`` (square pixel cells, as ORB-SLAM buckets its keypoints) or
``spread="sphere"`` (HEALPix cells of equal solid angle on the unit sphere), a frame with
more survivors ``N`` than the budget ``K`` keeps exactly ``K`` of them by this rule:

1. ``C`` = cells holding a survivor, ``q = ceil(K / C)``; ``r`` = a survivor's rank in its
   own cell (0 = the cell's best, in the order of :func:`~.merge.better`: score, then
   row, then column).
2. If ``T = sum_c min(n_c, q) <= K``: every survivor with ``r < q`` is kept and the
   ``K - T`` left go to the others, best score first.
3. Otherwise (``T > K``; only possible when some cells hold fewer than ``q``) every
   survivor with ``r < q - 1`` is kept (at most ``(q - 1) C < K``) and the rest of the
   budget goes to the cells' ``q``-th best (``r = q - 1``), best score first.

The kept survivors are then written best score first, as with ``spread="top"`` (the
output kernel of :mod:`~spherefast_warp.kernels.order` ranks them among themselves).
Nothing here runs unless the mode is grid or sphere and ``N > K``: with ``N <= K`` every
survivor is kept whatever the mode.

Steps (each walks the candidates by stride, like the merge): :data:`spread_cells` gives
each survivor its cell and counts the cells (and the non-empty ones); an exclusive scan
gives each cell's first slot; :data:`cell_fill` lists each cell's survivors;
:data:`spread_levels` counts, for each survivor, the better ones of its cell, up to ``q``
(it stops there: only ``min(r, q)`` matters); :data:`spread_classes` counts the
survivors competing for the rest of the budget per score bin; a scan; and
:data:`spread_select` ranks those among themselves (score bins, ties by the same order)
and marks the kept ones, counted per score bin for the output's ranking.

HEALPix cells are in the RING scheme with the optical axis (+z of the OpenCV camera
frame) at the north pole, so the cells a camera sees are a prefix ``0 .. ncells - 1`` of
the index: the buffers follow the field of view, not the whole sphere. The index is
computed in float64 the way HEALPix C++ ``vec2pix`` does (Gorski et al. 2005, ApJ 622,
759; ``healpy.vec2pix(nside, x, y, z)`` gives the same cells).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import warp as wp

from .frame import FrameParams, candidate
from .merge import better, score_bin

#: ``SpreadParams.mode`` values, index of :data:`MODES`.
MODES = ("top", "grid", "sphere")
#: Scalars at the start of the spread counters: non-empty cells, survivors with
#: ``r < q``, survivors with ``r < q - 1``.
NONEMPTY, BELOW_Q, BELOW_Q1 = 0, 1, 2
SCALARS = 4

_INV_HALFPI = wp.constant(wp.float64(2.0 / math.pi))
_TWOTHIRD = wp.constant(wp.float64(2.0 / 3.0))
_D0 = wp.constant(wp.float64(0.0))
_D1 = wp.constant(wp.float64(1.0))
_D3 = wp.constant(wp.float64(3.0))
_D4 = wp.constant(wp.float64(4.0))
_HALF = wp.constant(wp.float64(0.5))
_D075 = wp.constant(wp.float64(0.75))
_D099 = wp.constant(wp.float64(0.99))


@wp.struct
class SpreadParams:
    """How one frame spreads its budget (written per frame, like FrameParams).

    ``mode`` indexes :data:`MODES`; ``nside`` is the HEALPix resolution (sphere);
    ``grid_px`` the side of a pixel cell and ``grid_w`` the cells per row (grid);
    ``ncells`` the cells the buffers hold (a cell index is clamped below it).
    """

    mode: wp.int32
    nside: wp.int32
    grid_px: wp.int32
    grid_w: wp.int32
    ncells: wp.int32


@wp.func
def healpix_ring(nside: int, v: wp.vec3) -> int:
    """RING-scheme HEALPix index of direction ``v`` (any length > 0), as HEALPix C++
    ``vec2pix`` computes it (float64; the polar caps use sin(theta) near the poles)."""
    x = wp.float64(v[0])
    y = wp.float64(v[1])
    z = wp.float64(v[2])
    xl = _D1 / wp.sqrt(x * x + y * y + z * z)
    phi = _D0
    if x != _D0 or y != _D0:
        phi = wp.atan2(y, x)
    nz = z * xl
    za = wp.abs(nz)
    tt = phi * _INV_HALFPI  # in (-2, 2]: fmodulo(tt, 4) below
    if tt < _D0:
        tt = wp.mod(tt, _D4) + _D4
        if tt == _D4:
            tt = _D0
    elif tt >= _D4:
        tt = wp.mod(tt, _D4)
    ns = wp.float64(nside)
    if za <= _TWOTHIRD:
        nl4 = 4 * nside
        temp1 = ns * (_HALF + tt)
        temp2 = ns * nz * _D075
        jp = int(temp1 - temp2)
        jm = int(temp1 + temp2)
        ir = nside + 1 + jp - jm
        kshift = 1 - (ir & 1)
        t1 = jp + jm - nside + kshift + 1 + nl4 + nl4
        ip = (t1 >> 1) % nl4
        return 2 * nside * (nside - 1) + (ir - 1) * nl4 + ip
    tp = tt - wp.float64(int(tt))
    tmp = ns * wp.sqrt(_D3 * (_D1 - za))
    if za > _D099:
        tmp = ns * (wp.sqrt(x * x + y * y) * xl) / wp.sqrt((_D1 + za) / _D3)
    jp = int(tp * tmp)
    jm = int((_D1 - tp) * tmp)
    ir = jp + jm + 1
    ip = int(tt * wp.float64(ir)) % (4 * ir)
    if nz > _D0:
        return 2 * ir * (ir - 1) + ip
    return 12 * nside * nside - 2 * ir * (ir + 1) + ip


@wp.func
def active(sp: SpreadParams, params: FrameParams, total: int) -> bool:
    """True when this frame spreads: a grid or sphere mode and more survivors than K."""
    return sp.mode != 0 and total > params.max_keypoints


@functools.cache
def cells_kernel(bearing: Callable | None) -> wp.Kernel:
    """The kernel giving each survivor its cell; ``bearing`` is the model's device
    unprojection (as for :func:`~.order.output_kernel`), None when it has none (then the
    sphere mode is refused before launch and the kernel never sees it)."""

    @wp.kernel(enable_backward=False, module="unique")
    def spread_cells(
        params: wp.array(dtype=FrameParams),
        spread: wp.array(dtype=SpreadParams),
        base: wp.array(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        keep: wp.array(dtype=wp.int32),
        merged_xy: wp.array(dtype=wp.vec2),
        total: wp.array(dtype=wp.int32),
        size_wh: wp.vec2i,
        model: wp.array(dtype=wp.float64),
        stride: int,
        cell_of: wp.array(dtype=wp.int32),
        cells: wp.array(dtype=wp.int32),
        scalars: wp.array(dtype=wp.int32),
    ):
        sp = spread[0]
        if not active(sp, params[0], total[0]):
            return
        t = wp.tid()
        while True:
            g = candidate(t, base, count)
            if g < 0:
                break
            t += stride
            if keep[g] == 0:
                continue
            # the output row's position (order.output_kernel clamps the same way)
            p = merged_xy[g]
            x = wp.clamp(p[0], 0.0, float(size_wh[0] - 1))
            y = wp.clamp(p[1], 0.0, float(size_wh[1] - 1))
            c = int(0)  # noqa: UP018 - a dynamic variable: the branches below assign it
            if sp.mode == 1:
                c = (int(y) // sp.grid_px) * sp.grid_w + int(x) // sp.grid_px
            else:
                if wp.static(bearing is not None):
                    c = healpix_ring(sp.nside, wp.static(bearing)(model, x, y))
            c = wp.clamp(c, 0, sp.ncells - 1)
            cell_of[g] = c
            if wp.atomic_add(cells, c, 1) == 0:
                wp.atomic_add(scalars, NONEMPTY, 1)

    return spread_cells


@wp.kernel(enable_backward=False)
def cell_fill(
    params: wp.array(dtype=FrameParams),
    spread: wp.array(dtype=SpreadParams),
    base: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    keep: wp.array(dtype=wp.int32),
    total: wp.array(dtype=wp.int32),
    cell_of: wp.array(dtype=wp.int32),
    cell_start: wp.array(dtype=wp.int32),
    stride: int,
    cursor: wp.array(dtype=wp.int32),
    items: wp.array(dtype=wp.int32),
):
    """List each cell's survivors at ``items[cell_start[c] ..]`` (in any order)."""
    if not active(spread[0], params[0], total[0]):
        return
    t = wp.tid()
    while True:
        g = candidate(t, base, count)
        if g < 0:
            break
        t += stride
        if keep[g] != 0:
            c = cell_of[g]
            items[cell_start[c] + wp.atomic_add(cursor, c, 1)] = g


@wp.func
def budget_q(params: FrameParams, scalars: wp.array(dtype=wp.int32)) -> int:
    """``q = ceil(K / C)``, the per-cell budget."""
    k = params.max_keypoints
    c = scalars[NONEMPTY]
    return (k + c - 1) // c


@wp.func
def last_level(params: FrameParams, scalars: wp.array(dtype=wp.int32)) -> int:
    """The level whose survivors share what is left of the budget (rule 2: q, rule 3:
    q - 1); every lower level is kept whole."""
    q = budget_q(params, scalars)
    if scalars[BELOW_Q] <= params.max_keypoints:
        return q
    return q - 1


@wp.kernel(enable_backward=False)
def spread_levels(
    params: wp.array(dtype=FrameParams),
    spread: wp.array(dtype=SpreadParams),
    base: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    keep: wp.array(dtype=wp.int32),
    total: wp.array(dtype=wp.int32),
    cand_pix: wp.array(dtype=wp.vec3i),
    cell_of: wp.array(dtype=wp.int32),
    cells: wp.array(dtype=wp.int32),
    cell_start: wp.array(dtype=wp.int32),
    items: wp.array(dtype=wp.int32),
    stride: int,
    level: wp.array(dtype=wp.int32),
    scalars: wp.array(dtype=wp.int32),
):
    """``level[g] = min(r, q)``: the survivors of its cell better than it, up to q."""
    fp = params[0]
    if not active(spread[0], fp, total[0]):
        return
    q = budget_q(fp, scalars)
    t = wp.tid()
    while True:
        g = candidate(t, base, count)
        if g < 0:
            break
        t += stride
        if keep[g] == 0:
            continue
        me = cand_pix[g]
        c = cell_of[g]
        i = cell_start[c]
        end = i + cells[c]
        r = int(0)  # noqa: UP018 - a dynamic variable: the loop below counts in it
        while i < end and r < q:
            if better(cand_pix[items[i]], me):
                r += 1
            i += 1
        level[g] = r
        if r < q:
            wp.atomic_add(scalars, BELOW_Q, 1)
        if r < q - 1:
            wp.atomic_add(scalars, BELOW_Q1, 1)


@wp.kernel(enable_backward=False)
def spread_classes(
    params: wp.array(dtype=FrameParams),
    spread: wp.array(dtype=SpreadParams),
    base: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    keep: wp.array(dtype=wp.int32),
    total: wp.array(dtype=wp.int32),
    cand_pix: wp.array(dtype=wp.vec3i),
    level: wp.array(dtype=wp.int32),
    scalars: wp.array(dtype=wp.int32),
    stride: int,
    last_bins: wp.array(dtype=wp.int32),
):
    """Count the survivors of the last level per score bin."""
    fp = params[0]
    if not active(spread[0], fp, total[0]):
        return
    last = last_level(fp, scalars)
    t = wp.tid()
    while True:
        g = candidate(t, base, count)
        if g < 0:
            break
        t += stride
        if keep[g] != 0 and level[g] == last:
            wp.atomic_add(last_bins, score_bin(cand_pix[g][2]), 1)


@wp.kernel(enable_backward=False)
def spread_select(
    params: wp.array(dtype=FrameParams),
    spread: wp.array(dtype=SpreadParams),
    base: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    keep: wp.array(dtype=wp.int32),
    total: wp.array(dtype=wp.int32),
    cand_pix: wp.array(dtype=wp.vec3i),
    level: wp.array(dtype=wp.int32),
    scalars: wp.array(dtype=wp.int32),
    bins: wp.array(dtype=wp.int32),
    bin_start: wp.array(dtype=wp.int32),
    bin_items: wp.array(dtype=wp.int32),
    last_start: wp.array(dtype=wp.int32),
    stride: int,
    sel: wp.array(dtype=wp.int32),
    sel_bins: wp.array(dtype=wp.int32),
):
    """Mark the kept survivors (``sel``) and count them per score bin."""
    fp = params[0]
    if not active(spread[0], fp, total[0]):
        return
    last = last_level(fp, scalars)
    whole = scalars[BELOW_Q]
    if last != budget_q(fp, scalars):
        whole = scalars[BELOW_Q1]
    room = fp.max_keypoints - whole
    t = wp.tid()
    while True:
        g = candidate(t, base, count)
        if g < 0:
            break
        t += stride
        if keep[g] == 0:
            continue
        lv = level[g]
        me = cand_pix[g]
        b = score_bin(me[2])
        s = int(0)  # noqa: UP018 - a dynamic variable: the branches below assign it
        if lv < last:
            s = 1
        elif lv == last:
            # rank among the last level: its bins before b, then ties within b
            rank = last_start[b]
            for i in range(bin_start[b], bin_start[b] + bins[b]):
                h = bin_items[i]
                if level[h] == last and better(cand_pix[h], me):
                    rank += 1
            if rank < room:
                s = 1
        sel[g] = s
        if s != 0:
            wp.atomic_add(sel_bins, b, 1)


#: Kernels without a model-dependent part (for warm-up).
KERNELS = (cell_fill, spread_levels, spread_classes, spread_select)
