"""The sphere descriptor's kernels: integral image, patch frames, orientation, bits.

The host side (:mod:`spherefast_warp.descriptor`) describes the method; here are its four
steps, each a kernel of ``wp.tid()`` plus arithmetic:

1. :func:`integral_serial` (CPU) or :func:`integral_rows` and the blocked column scan
   (:func:`integral_col_blocks`, :func:`integral_col_carry`, :func:`integral_col_add`;
   CUDA): the uint32 integral image ``S[H+1, W+1]`` of the frame (box sums are four
   reads; uint32 wraps, and a box sum below 2**32 is exact modulo 2**32).
2. :func:`patch_kernel` (one thread per keypoint): the tangent frame ``(e1, e2)`` at the
   bearing, the 3 x 3 control points ``b + R (i e1 + j e2)``, ``i, j in {-1, 0, 1}``,
   projected through the lens, the biquadratic through them (18 coefficients: the patch's
   map from tangent-plane units ``(a, c) in [-1, 1]^2`` to pixels), the box half-width
   and the keep flag.
3. :func:`orient_kernel` (one thread per keypoint and disc row on CUDA, per keypoint
   on the CPU): integer intensity moments
   over the grid points of the unit disc, ``ORIENT_GRID`` steps to the radius.
4. :func:`bits_kernel` (one thread per keypoint and descriptor byte on CUDA, per
   keypoint on the CPU): the intensity
   centroid's direction ``(cos, sin)``, the rotated pattern pairs, one byte of comparisons;
   byte 0 also writes the angles.

Every sample position is rounded to the nearest pixel (``floor(x + 0.5)``) and read as a
box sum of the integral image: intensities, moments and comparisons are integers. All
float arithmetic is float64 with ``+ - * / sqrt`` only, compiled without FMA contraction
(``fuse_fp=False``), so the NumPy reference in ``tests/descriptor_reference.py`` reproduces
every bit.
"""

from __future__ import annotations

import functools
import math

import warp as wp

from .projection import atan2_basic, projection_func

#: Grid steps from the centre to the patch radius of the orientation disc: its grid points
#: (i, j) with i^2 + j^2 <= ORIENT_GRID^2 (113 of them) are summed. (A kernel argument:
#: Warp 1.19 merges equal-valued constants across types, and types a named 6 as the
#: float64 6.0 of another module.)
ORIENT_GRID = 6
#: Disc rows of the orientation kernel (its second launch dimension).
ORIENT_ROWS = 2 * ORIENT_GRID + 1
#: Pattern coordinates are integers in units of 1/PATTERN_SCALE of the patch radius.
PATTERN_SCALE = 127
_PATTERN_SCALE = wp.constant(wp.float64(PATTERN_SCALE))
#: Bytes per descriptor (256 bits).
DESCRIPTOR_BYTES = 32

_OPTIONS = {"fuse_fp": False, "enable_backward": False}

_Z = wp.constant(wp.float64(0.0))
_ONE = wp.constant(wp.float64(1.0))
_HALF = wp.constant(wp.float64(0.5))
_DEG = wp.constant(wp.float64(180.0 / math.pi))
_FULL_TURN = wp.constant(wp.float64(360.0))
#: 1 + bz below this: the bearing is within 0.0026 deg of straight backwards, where the
#: tangent frame (the minimal rotation from the optical axis) is undefined.
_BACKWARDS = wp.constant(wp.float64(1e-9))


@wp.kernel(enable_backward=False)
def integral_rows(img: wp.array2d(dtype=wp.uint8), s: wp.array2d(dtype=wp.uint32)):
    """Row prefix sums: ``s[y + 1, x + 1] = sum(img[y, :x + 1])`` (row 0 and column 0 stay 0)."""
    y = wp.tid()
    acc = wp.uint32(0)
    for x in range(img.shape[1]):
        acc = acc + wp.uint32(img[y, x])
        s[y + 1, x + 1] = acc


@wp.kernel(enable_backward=False)
def integral_col_blocks(s: wp.array2d(dtype=wp.uint32), rows_per_block: int):
    """Column prefix sums within blocks of ``rows_per_block`` rows, in place (CUDA: short
    dependent chains instead of one down the whole column)."""
    b, j = wp.tid()
    x = j + 1
    acc = wp.uint32(0)
    for y in range(1 + b * rows_per_block, wp.min(1 + (b + 1) * rows_per_block, s.shape[0])):
        acc = acc + s[y, x]
        s[y, x] = acc


@wp.kernel(enable_backward=False)
def integral_col_carry(
    s: wp.array2d(dtype=wp.uint32), rows_per_block: int, carry: wp.array2d(dtype=wp.uint32)
):
    """``carry[b, x]``: the sum of column x's blocks before block b (their last rows)."""
    x = wp.tid() + 1
    acc = wp.uint32(0)
    for b in range(carry.shape[0]):
        carry[b, x] = acc
        acc = acc + s[wp.min((b + 1) * rows_per_block, s.shape[0] - 1), x]


@wp.kernel(enable_backward=False)
def integral_col_add(
    s: wp.array2d(dtype=wp.uint32), rows_per_block: int, carry: wp.array2d(dtype=wp.uint32)
):
    """Add each block's carry: the blocked column sums become the full ones (mod 2**32)."""
    y, j = wp.tid()
    s[y + 1, j + 1] = s[y + 1, j + 1] + carry[y // rows_per_block, j + 1]


@wp.kernel(enable_backward=False)
def integral_serial(img: wp.array2d(dtype=wp.uint8), s: wp.array2d(dtype=wp.uint32)):
    """The whole integral image in one thread, row by row (the CPU's cache-friendly order;
    :func:`integral_rows` and the blocked column scan give the same array on CUDA)."""
    for y in range(img.shape[0]):
        acc = wp.uint32(0)
        for x in range(img.shape[1]):
            acc = acc + wp.uint32(img[y, x])
            s[y + 1, x + 1] = s[y, x + 1] + acc


@wp.func
def _half_diff(fm: wp.float64, fp: wp.float64) -> wp.float64:
    return (fp - fm) * _HALF


@wp.func
def _curv(fm: wp.float64, f0: wp.float64, fp: wp.float64) -> wp.float64:
    return (fp + fm) * _HALF - f0


@wp.func
def _quadratic(m: wp.mat33d, coef: wp.array2d(dtype=wp.float64), i: int, at: int):
    """Biquadratic coefficients of values ``m[a + 1, c + 1]`` at a, c in {-1, 0, 1}.

    ``coef[i, at + 3 k + l]`` multiplies ``a^k c^l``: first 1-D in ``a`` per column ``c``
    (``g_k(c)``), then 1-D in ``c`` for each ``g_k``.
    """
    for col in range(3):
        g0 = m[1, col]
        g1 = _half_diff(m[0, col], m[2, col])
        g2 = _curv(m[0, col], m[1, col], m[2, col])
        coef[i, at + col] = g0  # temporarily g_k(c) at [at + 3 k + col]
        coef[i, at + 3 + col] = g1
        coef[i, at + 6 + col] = g2
    for k in range(3):
        gm = coef[i, at + 3 * k]
        g0 = coef[i, at + 3 * k + 1]
        gp = coef[i, at + 3 * k + 2]
        coef[i, at + 3 * k] = g0
        coef[i, at + 3 * k + 1] = _half_diff(gm, gp)
        coef[i, at + 3 * k + 2] = _curv(gm, g0, gp)


#: A patch map: rows C00, C01, C02, C10, C11, C20 of the quadratic (below), columns x, y.
mat62d = wp.types.matrix(shape=(6, 2), dtype=wp.float64)


@wp.func
def patch_eval(m: mat62d, a: wp.float64, c: wp.float64) -> wp.vec2d:
    """The quadratic part of the biquadratic ``sum C_kl a^k c^l``: its terms of total
    degree <= 2, for x and y at once (two-wide vectors). Dropping a^2 c, a c^2 and a^2 c^2
    saves 6 of 16 operations per coordinate and moves the worst sample on the 190-degree
    lens from 0.067 to 0.088 px off the exact projection (``tests/test_descriptor.py``)."""
    return m[0] + c * (m[1] + c * m[2]) + a * (m[3] + c * m[4] + a * m[5])


@wp.func
def patch_map(coef: wp.array2d(dtype=wp.float64), i: int) -> mat62d:
    """Keypoint ``i``'s quadratic from its coefficients ``coef[i, at + 3 k + l]``."""
    return mat62d(
        coef[i, 0], coef[i, 9], coef[i, 1], coef[i, 10], coef[i, 2], coef[i, 11],
        coef[i, 3], coef[i, 12], coef[i, 4], coef[i, 13], coef[i, 6], coef[i, 15],
    )  # fmt: skip


@wp.func
def nearest(v: wp.float64) -> int:
    """Round half up, ``int(v + 0.5)`` (truncation: ``floor`` for every v > -0.5; callers
    clamp to >= 0, where the two agree, or use it only on checked positive values)."""
    return int(v + _HALF)


@wp.func
def patch_pixel(m: mat62d, a: wp.float64, c: wp.float64, h: int, w: int, hh: int) -> wp.vec2i:
    """Nearest pixel of tangent point (a, c), clamped so that its box stays in the image."""
    p = patch_eval(m, a, c)
    return wp.vec2i(wp.clamp(nearest(p[0]), h, w - 1 - h), wp.clamp(nearest(p[1]), h, hh - 1 - h))


@wp.func
def box_sum(s: wp.array2d(dtype=wp.uint32), p: wp.vec2i, h: int) -> wp.uint32:
    """Sum of the (2h + 1)^2 pixels centred on p (exact: the true sum is below 2**32)."""
    x0 = p[0] - h
    y0 = p[1] - h
    x1 = p[0] + h + 1
    y1 = p[1] + h + 1
    return s[y1, x1] - s[y0, x1] - s[y1, x0] + s[y0, x0]


@functools.cache
def patch_kernel(kind: str) -> wp.Kernel:
    """Per keypoint: control points through the lens, the patch map, box size, keep flag.

    Kernel arguments: ``params`` (projection layout, float64), ``bearings`` vec3 ``[N]``,
    ``radius`` float64 ``[N]`` (patch radius, radians on the tangent plane), the image
    ``width`` and ``height``, ``mask`` uint8 ``[H, W]`` and ``use_mask`` (0: ``mask`` is a
    placeholder), ``box_frac`` (box half-width over the patch's pixel
    radius); outputs ``coef`` float64 ``[N, 18]``, ``box`` int32 ``[N]``, ``keep`` int32 ``[N]``.

    Raises:
        ParameterError: ``kind`` has no device projection.
    """
    project = projection_func(kind)

    @wp.kernel(module="unique", module_options=_OPTIONS)
    def describe_patch(
        params: wp.array(dtype=wp.float64),
        bearings: wp.array(dtype=wp.vec3),
        radius: wp.array(dtype=wp.float64),
        width: int,
        height: int,
        mask: wp.array2d(dtype=wp.uint8),
        use_mask: int,
        box_frac: wp.float64,
        coef: wp.array2d(dtype=wp.float64),
        box: wp.array(dtype=wp.int32),
        keep: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        bf = bearings[i]
        bx = wp.float64(bf[0])
        by = wp.float64(bf[1])
        bz = wp.float64(bf[2])
        r = radius[i]
        good = wp.int32(1)
        if not (_ONE + bz > _BACKWARDS):
            good = 0
            bz = _Z  # any finite frame; the keypoint is dropped
        inv = _ONE / (_ONE + bz)
        # minimal rotation z -> b applied to x and y (as the sphere rings do)
        e1x = _ONE - bx * bx * inv
        e1y = -(bx * by * inv)
        e1z = -bx
        e2x = -(bx * by * inv)
        e2y = _ONE - by * by * inv
        e2z = -by
        px = wp.mat33d()
        py = wp.mat33d()
        for j in range(3):
            for k in range(3):
                sa = wp.float64(j - 1) * r
                sc = wp.float64(k - 1) * r
                v = wp.vec3d(
                    bx + sa * e1x + sc * e2x, by + sa * e1y + sc * e2y, bz + sa * e1z + sc * e2z
                )
                p = project(params, v)
                px[j, k] = p[0]
                py[j, k] = p[1]
                if p[2] == _Z:
                    good = 0
        _quadratic(px, coef, i, 0)
        _quadratic(py, coef, i, 9)
        det = coef[i, 3] * coef[i, 10] - coef[i, 1] * coef[i, 12]
        rpx = wp.sqrt(wp.abs(det))
        h = wp.int32(0)
        if rpx < wp.float64(1.0e6):  # NaN too: the keypoint is then dropped below
            h = nearest(box_frac * rpx)
        else:
            good = 0
        lo = wp.float64(h + 1)
        hix = wp.float64(width - 2 - h)
        hiy = wp.float64(height - 2 - h)
        for j in range(3):
            for k in range(3):
                x = px[j, k]
                y = py[j, k]
                if not (x >= lo and x <= hix and y >= lo and y <= hiy):
                    good = 0
                elif use_mask != 0:
                    if mask[nearest(y), nearest(x)] == wp.uint8(0):
                        good = 0
        box[i] = h
        keep[i] = good

    return describe_patch


@wp.kernel(module="unique", module_options=_OPTIONS)
def orient_kernel(
    coef: wp.array2d(dtype=wp.float64),
    box: wp.array(dtype=wp.int32),
    keep: wp.array(dtype=wp.int32),
    s: wp.array2d(dtype=wp.uint32),
    grid: int,
    rows_per_thread: int,
    m10: wp.array2d(dtype=wp.int64),
    m01: wp.array2d(dtype=wp.int64),
):
    """Moments ``sum i S``, ``sum j S`` over rows ``j = row - grid`` of the disc
    (``grid`` = ORIENT_GRID), ``rows_per_thread`` rows from ``t * rows_per_thread``."""
    i, t = wp.tid()
    m = patch_map(coef, i)
    h = box[i]
    w = s.shape[1] - 1
    hh = s.shape[0] - 1
    for row in range(t * rows_per_thread, wp.min((t + 1) * rows_per_thread, 2 * grid + 1)):
        a10 = wp.int64(0)
        a01 = wp.int64(0)
        if keep[i] != 0:
            dy = row - grid
            half = wp.int32(0)
            while (half + 1) * (half + 1) + dy * dy <= grid * grid:
                half = half + 1
            c = wp.float64(dy) / wp.float64(grid)
            for dx in range(-half, half + 1):
                a = wp.float64(dx) / wp.float64(grid)
                total = wp.int64(box_sum(s, patch_pixel(m, a, c, h, w, hh), h))
                a10 = a10 + wp.int64(dx) * total
                a01 = a01 + wp.int64(dy) * total
        m10[i, row] = a10
        m01[i, row] = a01


@wp.kernel(module="unique", module_options=_OPTIONS)
def bits_kernel(
    coef: wp.array2d(dtype=wp.float64),
    box: wp.array(dtype=wp.int32),
    keep: wp.array(dtype=wp.int32),
    s: wp.array2d(dtype=wp.uint32),
    m10: wp.array2d(dtype=wp.int64),
    m01: wp.array2d(dtype=wp.int64),
    pattern: wp.array(dtype=wp.vec4i),
    bytes_per_thread: int,
    desc: wp.array2d(dtype=wp.uint8),
    angle: wp.array(dtype=wp.float32),
    image_angle: wp.array(dtype=wp.float32),
):
    """Bytes ``t * bytes_per_thread ...`` of keypoint ``i``: bit k of byte b is
    [box sum at p1 < box sum at p2] of pattern pair 8 b + k. (The CPU runs one thread per
    keypoint, CUDA one per byte.)"""
    i, t = wp.tid()
    b0 = t * bytes_per_thread
    b1 = wp.min(b0 + bytes_per_thread, desc.shape[1])
    if keep[i] == 0:
        for b in range(b0, b1):
            desc[i, b] = wp.uint8(0)
        if b0 == 0:
            angle[i] = 0.0
            image_angle[i] = -1.0
        return
    t10 = wp.int64(0)
    t01 = wp.int64(0)
    for row in range(m10.shape[1]):
        t10 = t10 + m10[i, row]
        t01 = t01 + m01[i, row]
    f10 = wp.float64(t10)
    f01 = wp.float64(t01)
    norm = wp.sqrt(f10 * f10 + f01 * f01)
    cs = _ONE
    sn = _Z
    if norm > _Z:
        cs = f10 / norm
        sn = f01 / norm
    h = box[i]
    w = s.shape[1] - 1
    hh = s.shape[0] - 1
    m = patch_map(coef, i)
    cu = cs / _PATTERN_SCALE
    su = sn / _PATTERN_SCALE
    for b in range(b0, b1):
        byte = wp.int32(0)
        for k in range(8):
            q = pattern[8 * b + k]
            u1 = wp.float64(q[0])
            v1 = wp.float64(q[1])
            u2 = wp.float64(q[2])
            v2 = wp.float64(q[3])
            p1 = patch_pixel(m, cu * u1 - su * v1, su * u1 + cu * v1, h, w, hh)
            p2 = patch_pixel(m, cu * u2 - su * v2, su * u2 + cu * v2, h, w, hh)
            if box_sum(s, p1, h) < box_sum(s, p2, h):
                byte = byte | (1 << k)
        desc[i, b] = wp.uint8(byte)
    if b0 == 0:
        angle[i] = wp.float32(atan2_basic(f01, f10))
        # the patch's first axis rotated by the angle, in the image (Jacobian at the centre)
        dx = m[3, 0] * cs + m[1, 0] * sn
        dy = m[3, 1] * cs + m[1, 1] * sn
        deg = atan2_basic(dy, dx) * _DEG
        if deg < _Z:
            deg = deg + _FULL_TURN
        image_angle[i] = wp.float32(deg)
