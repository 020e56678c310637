"""The FAST segment test and score on a 16-point ring (Rosten & Drummond 2006).

One kernel source serves every ring mode on CPU and CUDA. A pixel is a corner when ``n``
contiguous ring samples (of 16, circularly) are all brighter than ``centre + t`` or all
darker than ``centre - t``. Its score is OpenCV's: the largest threshold at which it is
still a corner, computed here in 1/256 intensity units as ``max over arcs of n of the
min |s - c|`` (the pixel is a corner at ``t`` iff ``score > 256 t``).
Variants (arc length n, per-pixel vs uniform ring) are compile-time constants of a small
kernel factory.
"""

from __future__ import annotations

import functools

import warp as wp

from .sampling import ring_sample

vec16i = wp.types.vector(length=16, dtype=wp.int32)

_BIG = 1 << 30


@functools.cache
def score_kernel(n: int, per_pixel: bool) -> wp.Kernel:
    """The segment-test kernel for arc length ``n`` (9..16).

    Launch dims ``(rows, width)``; row ``i`` of the launch is image row ``row0 + i``.
    Writes ``scores[y, x]`` (0 = not a corner) and ``arcs[y, x]``: ``2 * start + len - 1``
    of the longest passing run of the winning polarity (-1 when all 16 pass), from which
    the detector derives the direction of the corner's apex.
    """
    compass_needed = n // 4  # every arc of n >= 9 contains at least n // 4 of points 0, 4, 8, 12

    @wp.kernel(enable_backward=False, module="unique")
    def fast_score(
        img: wp.array2d(dtype=wp.uint8),
        mask: wp.array2d(dtype=wp.uint8),
        lut: wp.array2d(dtype=wp.int32),
        threshold: int,
        row0: int,
        scores: wp.array2d(dtype=wp.int32),
        arcs: wp.array2d(dtype=wp.int32),
    ):
        i, x = wp.tid()
        y = row0 + i
        h = img.shape[0]
        w = img.shape[1]
        if mask[y, x] == wp.uint8(0):
            scores[y, x] = 0
            return
        p = 0
        if wp.static(per_pixel):
            p = y * w + x
        c = int(img[y, x]) * 256
        hi = c + threshold * 256
        lo = c - threshold * 256
        nb = 0
        nd = 0
        for q in range(4):
            s = ring_sample(img, x, y, lut[p, q * 4], w, h)
            if s > hi:
                nb += 1
            if s < lo:
                nd += 1
        if nb < compass_needed and nd < compass_needed:
            scores[y, x] = 0
            return
        d = vec16i()
        bm = 0
        dm = 0
        for k in range(16):
            s = ring_sample(img, x, y, lut[p, k], w, h)
            d[k] = s - c
            if s > hi:
                bm = bm | (1 << k)
            if s < lo:
                dm = dm | (1 << k)
        # Runs of n set bits on the circle: double the mask (bits 16..30 suffice) and AND
        # it with its shifts; bit j survives iff bits j..j+n-1 are all set.
        b2 = bm | ((bm & 0x7FFF) << 16)
        d2 = dm | ((dm & 0x7FFF) << 16)
        ab = b2
        ad = d2
        for k in range(1, n):
            ab = ab & (b2 >> k)
            ad = ad & (d2 >> k)
        if (ab & 0xFFFF) == 0 and (ad & 0xFFFF) == 0:
            scores[y, x] = 0
            return
        best_b = -_BIG
        best_d = -_BIG
        for j in range(16):
            mn_b = _BIG
            mn_d = _BIG
            for k in range(n):
                v = d[(j + k) & 15]
                mn_b = wp.min(mn_b, v)
                mn_d = wp.min(mn_d, -v)
            best_b = wp.max(best_b, mn_b)
            best_d = wp.max(best_d, mn_d)
        m = dm
        if best_b >= best_d:
            m = bm
        scores[y, x] = wp.max(best_b, best_d)
        arcs[y, x] = longest_run(m)

    return fast_score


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
