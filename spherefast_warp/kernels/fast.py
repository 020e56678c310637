"""The FAST segment test and score on a 16-point ring (Rosten & Drummond 2006).

One kernel source serves every ring layout on CPU and CUDA. A pixel is a corner when ``n``
contiguous ring samples (of 16, circularly) are all brighter than ``centre + t`` or all
darker than ``centre - t``. Its score is OpenCV's: the largest threshold at which it is
still a corner, computed here in 1/256 intensity units as ``max over arcs of n of the
min |s - c|`` (the pixel is a corner at ``t`` iff ``score > 256 t``).

Speed (the 2010 report left it open): as in Rosten's FAST, the compass points are tested
first. Every arc of ``n >= 9`` contains point 0 or 8, and at least ``n // 4`` of the
points 0, 4, 8, 12, so most pixels are rejected after 2 or 4 samples. A thread of
:func:`score_kernel` scans ``span`` pixels of one row: ``span = width`` on the CPU (one
call per row: Warp's per-thread overhead would otherwise dominate), ``span = 1`` on CUDA.
The CPU detector normally runs the native row kernels instead
(:mod:`~spherefast_warp.kernels.native_rows`, a transcription of :func:`corner_test` in
SIMD vectors), or for the radial layout :func:`candidate_score_kernel` on the pixels a
host pre-filter (:mod:`spherefast_warp.prefilter`) could not reject, which calls the same
:func:`corner_test`. The ring layout is a compile-time constant of the kernel factories;
``t`` and ``n`` are read per frame from :class:`~spherefast_warp.kernels.frame.FrameParams`.
"""

from __future__ import annotations

import functools

import warp as wp

from .frame import FrameParams
from .sampling import LAYOUTS, RingTable, ring_words, sample_point, vec16i

_BIG = 1 << 30


@wp.func
def has_run(m: int, n: int) -> bool:
    """True when the 16-bit mask ``m`` has ``n`` (9..16) circularly contiguous set bits.

    Double the mask (bits 16..30 suffice) and AND it with its shifts: after shifts by
    1, 2 and 4, bit j is set iff bits j..j+7 are; one more shift by ``n - 8`` extends
    that to j..j+n-1. Four ANDs instead of n - 1.
    """
    r = m | ((m & 0x7FFF) << 16)
    r = r & (r >> 1)
    r = r & (r >> 2)
    r = r & (r >> 4)
    r = r & (r >> (n - 8))
    return (r & 0xFFFF) != 0


@wp.func
def longest_run(m: int) -> int:
    """``2 * start + length - 1`` of the longest circular run of set bits of a 16-bit mask.

    Ties go to the lowest start; -1 when all 16 bits are set (or none). Without branches:
    after ``i`` ANDs of the doubled mask with its shifts, bit j is set iff a run of
    ``i + 1`` starts at j; the last non-empty level gives the length, its lowest bit the
    start (a window as long as the longest run is a whole run).
    """
    r = m | ((m & 0x7FFF) << 16)
    length = wp.int32(0)
    starts = wp.int32(0)
    for i in range(16):
        level = r & 0xFFFF
        length = wp.where(level != 0, i + 1, length)
        starts = wp.where(level != 0, level, starts)
        r = r & (r >> 1)
    low = starts & (-starts)
    start = (
        wp.where((low & 0xFF00) != 0, 8, 0)
        + wp.where((low & 0xF0F0) != 0, 4, 0)
        + wp.where((low & 0xCCCC) != 0, 2, 0)
        + wp.where((low & 0xAAAA) != 0, 1, 0)
    )
    return wp.where(length == 16, -1, 2 * start + length - 1)


@wp.func
def best_arc(d: vec16i, n: int) -> wp.vec2i:
    """(max over arcs of n of the arc's min d, the same for -d): bright and dark scores.

    Window minima by doubling (widths 2, 4, 8, then 8 + (n - 8)): 64 compares, not 16 n.
    """
    lo = vec16i()
    hi = vec16i()
    for a in range(16):
        lo[a] = wp.min(d[a], d[(a + 1) & 15])
        hi[a] = wp.max(d[a], d[(a + 1) & 15])
    for width in range(2):
        step = 2 << width  # 2, then 4
        lo2 = vec16i()
        hi2 = vec16i()
        for a in range(16):
            lo2[a] = wp.min(lo[a], lo[(a + step) & 15])
            hi2[a] = wp.max(hi[a], hi[(a + step) & 15])
        lo = lo2
        hi = hi2
    best_b = -_BIG
    best_d = -_BIG
    for a in range(16):
        best_b = wp.max(best_b, wp.min(lo[a], lo[(a + n - 8) & 15]))
        best_d = wp.max(best_d, -wp.max(hi[a], hi[(a + n - 8) & 15]))
    return wp.vec2i(best_b, best_d)


@functools.cache
def corner_test(layout: str) -> wp.Function:
    """The segment test and score of one pixel for ring ``layout``, shared by both kernels.

    ``corner(img, ring, x, y, n, tt)`` returns ``(score, arc mask)``, score 0 when (x, y) is
    not a corner; ``tt`` is the threshold in 1/256 units. The caller has already checked
    the pixel's masks.
    """
    mode = LAYOUTS[layout]

    @wp.func
    def corner(
        img: wp.array2d(dtype=wp.uint8), ring: RingTable, x: int, y: int, n: int, tt: int
    ) -> wp.vec2i:
        need = n // 4
        words = ring_words(wp.static(mode), ring, x, y, img.shape[1])
        c = int(img[y, x]) * 256
        hi = c + tt
        lo = c - tt
        s0 = sample_point(wp.static(mode), ring, words, img, x, y, 0)
        s8 = sample_point(wp.static(mode), ring, words, img, x, y, 8)
        if not (s0 > hi or s8 > hi or s0 < lo or s8 < lo):
            return wp.vec2i(0, 0)
        s4 = sample_point(wp.static(mode), ring, words, img, x, y, 4)
        s12 = sample_point(wp.static(mode), ring, words, img, x, y, 12)
        nb = int(s0 > hi) + int(s4 > hi) + int(s8 > hi) + int(s12 > hi)
        nd = int(s0 < lo) + int(s4 < lo) + int(s8 < lo) + int(s12 < lo)
        if nb < need and nd < need:
            return wp.vec2i(0, 0)
        d = vec16i()
        bm = wp.int32(0)
        dm = wp.int32(0)
        for k in range(16):
            s = sample_point(wp.static(mode), ring, words, img, x, y, k)
            d[k] = s - c
            if s > hi:
                bm = bm | (1 << k)
            if s < lo:
                dm = dm | (1 << k)
        if not (has_run(bm, n) or has_run(dm, n)):
            return wp.vec2i(0, 0)
        best = best_arc(d, n)
        m = dm
        if best[0] >= best[1]:
            m = bm
        return wp.vec2i(wp.max(best[0], best[1]), m)

    return corner


@functools.cache
def score_kernel(layout: str) -> wp.Kernel:
    """The segment-test kernel for ring ``layout`` (any n: read from the frame params).

    Launch dims ``(rows, ceil(width / span))``; thread ``(i, j)`` scans pixels
    ``j * span .. (j + 1) * span - 1`` of image row ``row0 + i``. Writes ``scores[y, x]``
    (0 = not a corner) and, for corners, ``arcs[y, x]``: the 16-bit mask of passing points of
    the winning polarity (the NMS kernel turns it into the apex direction, for survivors
    only).
    """
    corner = corner_test(layout)

    @wp.kernel(enable_backward=False, module="unique")
    def fast_score(
        img: wp.array2d(dtype=wp.uint8),
        mask: wp.array2d(dtype=wp.uint8),
        frame_mask: wp.array2d(dtype=wp.uint8),
        ring: RingTable,
        params: wp.array(dtype=FrameParams),
        row0: int,
        span: int,
        scores: wp.array2d(dtype=wp.int32),
        arcs: wp.array2d(dtype=wp.int32),
    ):
        i, j = wp.tid()
        y = row0 + i
        w = img.shape[1]
        fp = params[0]
        tt = fp.threshold * 256
        for x in range(j * span, wp.min(j * span + span, w)):
            # one write per pixel: the halo rows are written by two bands at once, and a
            # neighbour band's NMS must never read a passing 0 there
            score = wp.int32(0)
            arc = wp.int32(0)
            if mask[y, x] != wp.uint8(0):
                tested = True
                if fp.use_frame_mask != 0:
                    tested = frame_mask[y, x] != wp.uint8(0)
                if tested:
                    r = corner(img, ring, x, y, fp.n, tt)
                    score = r[0]
                    arc = r[1]
            scores[y, x] = score
            if score != 0:
                arcs[y, x] = arc

    return fast_score


@functools.cache
def candidate_score_kernel(layout: str) -> wp.Kernel:
    """The segment test on the candidates of a pre-filter only (the CPU path).

    ``cand`` holds 16 bits per pixel of rows ``row0 ..`` (row i: image row ``row0 + i``;
    non-zero: test it, the ring table's mask already applied), read 4 at a time as
    ``uint64`` words so that runs of rejected pixels cost one load per 4. Thread ``i``
    scans image row ``row0 + i``. Scores are written for corners only (``scores`` is all
    zero elsewhere: the caller clears what a frame wrote, see
    :func:`~spherefast_warp.kernels.corner_list.clear_scores`); each corner of rows
    ``keep0 .. keep1 - 1`` is appended as (pixel index, arc mask) to ``corners`` at
    ``count[0]``.
    """
    corner = corner_test(layout)

    @wp.kernel(enable_backward=False, module="unique")
    def fast_score_candidates(
        img: wp.array2d(dtype=wp.uint8),
        frame_mask: wp.array2d(dtype=wp.uint8),
        cand: wp.array2d(dtype=wp.uint64),
        ring: RingTable,
        params: wp.array(dtype=FrameParams),
        row0: int,
        keep0: int,
        keep1: int,
        scores: wp.array2d(dtype=wp.int32),
        corners: wp.array(dtype=wp.vec2i),
        count: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        y = row0 + i
        w = img.shape[1]
        fp = params[0]
        tt = fp.threshold * 256
        keep = y >= keep0 and y < keep1
        lanes = 4 + 0 * i  # a run-time bound: the lane loop stays rolled
        for j in range(cand.shape[1]):
            word = cand[i, j]
            if word == wp.uint64(0):
                continue
            for b in range(lanes):
                if ((word >> wp.uint64(16 * b)) & wp.uint64(0xFFFF)) != wp.uint64(0):
                    x = 4 * j + b
                    if fp.use_frame_mask != 0 and frame_mask[y, x] == wp.uint8(0):
                        continue
                    r = corner(img, ring, x, y, fp.n, tt)
                    if r[0] != 0:
                        scores[y, x] = r[0]
                        if keep:
                            corners[wp.atomic_add(count, 0, 1)] = wp.vec2i(y * w + x, r[1])

    return fast_score_candidates
