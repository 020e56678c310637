"""The FAST segment test and score on a 16-point ring (Rosten & Drummond 2006).

One kernel source serves every ring layout on CPU and CUDA. A pixel is a corner when ``n``
contiguous ring samples (of 16, circularly) are all brighter than ``centre + t`` or all
darker than ``centre - t``. Its score is OpenCV's: the largest threshold at which it is
still a corner, computed here in 1/256 intensity units as ``max over arcs of n of the
min |s - c|`` (the pixel is a corner at ``t`` iff ``score > 256 t``).

Speed (the 2010 report left it open): as in Rosten's FAST, the compass points are tested
first. Every arc of ``n >= 9`` contains point 0 or 8, and at least ``n // 4`` of the
points 0, 4, 8, 12, so most pixels are rejected after 2 or 4 samples. A thread scans
``span`` pixels of one row: ``span = width`` on the CPU (one call per row: Warp's
per-thread overhead would otherwise dominate), ``span = 1`` on CUDA.
Variants (arc length n, ring layout) are compile-time constants of small kernel factories.
"""

from __future__ import annotations

import functools

import warp as wp

from .sampling import affine_point, hi16, lo16, radial_words, ring_sample, vec16i

_BIG = 1 << 30

#: Ring layouts (see :mod:`spherefast_warp.lut`), as compile-time kernel constants.
LAYOUTS = {"uniform": 0, "exact": 1, "affine": 2, "radial": 3}


@wp.func
def ring_point(
    layout: int, lut: wp.array2d(dtype=wp.int32), p: int, t: int, m0: int, m1: int, k: int
) -> wp.vec2i:
    """Fixed-point offset of ring point ``k`` (``layout`` is a literal: folded away)."""
    if layout < 2:
        q = lut[p, k]
        return wp.vec2i(lo16(q), hi16(q))
    return affine_point(t, m0, m1, k)


@wp.func
def ring_words(
    layout: int,
    lut: wp.array2d(dtype=wp.int32),
    table: wp.array2d(dtype=wp.float32),
    frame: wp.array(dtype=wp.float32),
    x: int,
    y: int,
    w: int,
) -> wp.vec4i:
    """Where pixel (x, y)'s ring is: (table row p, affine words t, m0, m1) for ``layout``.

    ``layout`` is a literal (a kernel's compile-time constant): the other branches fold away.
    """
    p = wp.int32(0)
    t = wp.int32(0)
    m0 = wp.int32(0)
    m1 = wp.int32(0)
    if layout == 1 or layout == 2:
        p = y * w + x
    if layout == 2:
        t = lut[p, 0]
        m0 = lut[p, 1]
        m1 = lut[p, 2]
    if layout == 3:
        words = radial_words(table, frame, x, y)
        t = words[0]
        m0 = words[1]
        m1 = words[2]
    return wp.vec4i(p, t, m0, m1)


@functools.cache
def score_kernel(n: int, layout: str) -> wp.Kernel:
    """The segment-test kernel for arc length ``n`` (9..16) and ring ``layout``.

    Launch dims ``(rows, ceil(width / span))``; thread ``(i, j)`` scans pixels
    ``j * span .. (j + 1) * span - 1`` of image row ``row0 + i``. Writes ``scores[y, x]``
    (0 = not a corner) and, for corners, ``arcs[y, x]``: the 16-bit mask of passing points of
    the winning polarity (the NMS kernel turns it into the apex direction, for survivors
    only).
    """
    need = n // 4
    mode = LAYOUTS[layout]

    @wp.kernel(enable_backward=False, module="unique")
    def fast_score(
        img: wp.array2d(dtype=wp.uint8),
        mask: wp.array2d(dtype=wp.uint8),
        lut: wp.array2d(dtype=wp.int32),
        table: wp.array2d(dtype=wp.float32),
        frame: wp.array(dtype=wp.float32),
        threshold: int,
        row0: int,
        span: int,
        scores: wp.array2d(dtype=wp.int32),
        arcs: wp.array2d(dtype=wp.int32),
    ):
        i, j = wp.tid()
        y = row0 + i
        w = img.shape[1]
        xa = j * span
        xb = wp.min(xa + span, w)
        tt = threshold * 256
        for x in range(xa, xb):
            if mask[y, x] == wp.uint8(0):
                scores[y, x] = 0
                continue
            words = ring_words(mode, lut, table, frame, x, y, w)
            p = words[0]
            t = words[1]
            m0 = words[2]
            m1 = words[3]
            c = int(img[y, x]) * 256
            hi = c + tt
            lo = c - tt
            q = ring_point(mode, lut, p, t, m0, m1, 0)
            s0 = ring_sample(img, x, y, q[0], q[1])
            q = ring_point(mode, lut, p, t, m0, m1, 8)
            s8 = ring_sample(img, x, y, q[0], q[1])
            if not (s0 > hi or s8 > hi or s0 < lo or s8 < lo):
                scores[y, x] = 0
                continue
            q = ring_point(mode, lut, p, t, m0, m1, 4)
            s4 = ring_sample(img, x, y, q[0], q[1])
            q = ring_point(mode, lut, p, t, m0, m1, 12)
            s12 = ring_sample(img, x, y, q[0], q[1])
            nb = int(s0 > hi) + int(s4 > hi) + int(s8 > hi) + int(s12 > hi)
            nd = int(s0 < lo) + int(s4 < lo) + int(s8 < lo) + int(s12 < lo)
            if nb < need and nd < need:
                scores[y, x] = 0
                continue
            d = vec16i()
            bm = wp.int32(0)
            dm = wp.int32(0)
            for k in range(16):
                q = ring_point(mode, lut, p, t, m0, m1, k)
                s = ring_sample(img, x, y, q[0], q[1])
                d[k] = s - c
                if s > hi:
                    bm = bm | (1 << k)
                if s < lo:
                    dm = dm | (1 << k)
            if not (has_run(bm, n) or has_run(dm, n)):
                scores[y, x] = 0
                continue
            # max over the 16 arcs of the arc's min (bright) / max (dark): window minima by
            # doubling (widths 2, 4, 8, then 8 + (n - 8)), 64 compares instead of 16 n.
            lo2 = vec16i()
            hi2 = vec16i()
            for a in range(16):
                lo2[a] = wp.min(d[a], d[(a + 1) & 15])
                hi2[a] = wp.max(d[a], d[(a + 1) & 15])
            lo4 = vec16i()
            hi4 = vec16i()
            for a in range(16):
                lo4[a] = wp.min(lo2[a], lo2[(a + 2) & 15])
                hi4[a] = wp.max(hi2[a], hi2[(a + 2) & 15])
            lo8 = vec16i()
            hi8 = vec16i()
            for a in range(16):
                lo8[a] = wp.min(lo4[a], lo4[(a + 4) & 15])
                hi8[a] = wp.max(hi4[a], hi4[(a + 4) & 15])
            best_b = -_BIG
            best_d = -_BIG
            for a in range(16):
                best_b = wp.max(best_b, wp.min(lo8[a], lo8[(a + n - 8) & 15]))
                best_d = wp.max(best_d, -wp.max(hi8[a], hi8[(a + n - 8) & 15]))
            m = dm
            if best_b >= best_d:
                m = bm
            scores[y, x] = wp.max(best_b, best_d)
            arcs[y, x] = m

    return fast_score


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

    Ties go to the lowest start; -1 when all 16 bits are set.
    """
    if m == 0xFFFF:
        return -1
    best_len = 0
    best_start = 0
    for j in range(16):
        if ((m >> j) & 1) == 1 and ((m >> ((j + 15) & 15)) & 1) == 0:
            length = 0
            for k in range(16):
                if ((m >> ((j + k) & 15)) & 1) == 1 and length == k:
                    length += 1
            if length > best_len:
                best_len = length
                best_start = j
    return 2 * best_start + best_len - 1
