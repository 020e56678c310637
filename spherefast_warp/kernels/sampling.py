"""Fixed-point ring geometry and bilinear sampling (see :mod:`spherefast_warp.ring.layouts`).

Every layout ends in the same integer ring offsets ``(dx_q, dy_q)`` in 1/256 pixel, so
the bilinear sample is an exact integer on CPU, CUDA and in the NumPy reference:

* uniform / exact: 16 packed words ``(dy_q << 16) | (dx_q & 0xFFFF)``;
* affine: 3 packed words per pixel, ``t = (tx, ty)``, ``m0 = (m00, m10)``,
  ``m1 = (m01, m11)`` (int16 halves, 1/256 px), and point ``k`` is
  ``t + (m0 * C_k + m1 * S_k + 2**13) >> 14`` with ``C_k, S_k`` the Q14 cosine and sine
  of ring angle ``k`` (:data:`RING_COS_Q14`, :data:`RING_SIN_Q14`);
* radial: the affine words computed in-kernel from a table over the lens radius.
"""

from __future__ import annotations

import warp as wp

from ..ring import RING_COS_Q14, RING_SIN_Q14

vec16i = wp.types.vector(length=16, dtype=wp.int32)
_COS = vec16i(*[int(v) for v in RING_COS_Q14])
_SIN = vec16i(*[int(v) for v in RING_SIN_Q14])


@wp.func
def lo16(word: int) -> int:
    """Signed low half of a packed word."""
    return (word << 16) >> 16


@wp.func
def hi16(word: int) -> int:
    """Signed high half of a packed word."""
    return word >> 16


@wp.func
def affine_point(t: int, m0: int, m1: int, k: int) -> wp.vec2i:
    """Offset (dx_q, dy_q) of ring point ``k`` from the three affine words."""
    c = _COS[k]
    s = _SIN[k]
    dx = lo16(t) + ((lo16(m0) * c + lo16(m1) * s + 8192) >> 14)
    dy = hi16(t) + ((hi16(m0) * c + hi16(m1) * s + 8192) >> 14)
    return wp.vec2i(dx, dy)


@wp.func
def pack_pair(a: int, b: int) -> int:
    """``(b << 16) | (a & 0xFFFF)`` for int16-range a, b."""
    return (b << 16) | (a & 0xFFFF)


@wp.func
def radial_words(
    table: wp.array2d(dtype=wp.float32), frame: wp.array(dtype=wp.float32), x: int, y: int
) -> wp.vec3i:
    """Affine words of pixel (x, y) from the radial table (:mod:`spherefast_warp.ring.radial`)."""
    px = float(x) - frame[0]
    py = float(y) - frame[1]
    u = frame[2] * px + frame[3] * py
    v = frame[4] * px + frame[5] * py
    rho = wp.sqrt(u * u + v * v)
    cp = 1.0
    sp = 0.0
    if rho > 1.0e-6:
        cp = u / rho
        sp = v / rho
    sgn = frame[10]
    fi = wp.min(rho * frame[11], float(table.shape[0] - 1))
    i0 = wp.min(int(fi), table.shape[0] - 2)
    a = fi - float(i0)
    b = 1.0 - a
    r0 = b * table[i0, 0] + a * table[i0 + 1, 0]
    r1 = b * table[i0, 1] + a * table[i0 + 1, 1]
    r2 = b * table[i0, 2] + a * table[i0 + 1, 2]
    r3 = b * table[i0, 3] + a * table[i0 + 1, 3]
    r4 = b * table[i0, 4] + a * table[i0 + 1, 4]
    r5 = b * table[i0, 5] + a * table[i0 + 1, 5]
    # t_uv = R(phi) t0; N_uv = R(phi) N0 R(-s phi)  (s = +-1: the lens frame's handedness)
    tu0 = cp * r0 - sp * r1
    tu1 = sp * r0 + cp * r1
    # N0 R(-s phi): columns mix with (cos, s sin)
    a00 = r2 * cp - r3 * sgn * sp
    a01 = r2 * sgn * sp + r3 * cp
    a10 = r4 * cp - r5 * sgn * sp
    a11 = r4 * sgn * sp + r5 * cp
    n00 = cp * a00 - sp * a10
    n01 = cp * a01 - sp * a11
    n10 = sp * a00 + cp * a10
    n11 = sp * a01 + cp * a11
    # back to pixels: t = B t_uv, M = B N_uv; 1/256 px fixed point
    b00 = frame[6] * 256.0
    b01 = frame[7] * 256.0
    b10 = frame[8] * 256.0
    b11 = frame[9] * 256.0
    tx = int(wp.round(b00 * tu0 + b01 * tu1))
    ty = int(wp.round(b10 * tu0 + b11 * tu1))
    m00 = int(wp.round(b00 * n00 + b01 * n10))
    m10 = int(wp.round(b10 * n00 + b11 * n10))
    m01 = int(wp.round(b00 * n01 + b01 * n11))
    m11 = int(wp.round(b10 * n01 + b11 * n11))
    return wp.vec3i(pack_pair(tx, ty), pack_pair(m00, m10), pack_pair(m01, m11))


@wp.func
def ring_sample(img: wp.array2d(dtype=wp.uint8), x: int, y: int, dxq: int, dyq: int) -> int:
    """Intensity (1/256 units) at pixel (x, y) + the fixed-point offset (dxq, dyq).

    The four bilinear weights are products of the offset's 8-bit fractions, so the
    result is an exact integer. A zero fraction reads no right/lower neighbour.
    """
    fx = dxq & 255
    fy = dyq & 255
    x0 = x + (dxq >> 8)
    y0 = y + (dyq >> 8)
    i00 = int(img[y0, x0])
    if (fx | fy) == 0:
        return i00 << 8
    x1 = x0
    y1 = y0
    if fx != 0:
        x1 = x0 + 1
    if fy != 0:
        y1 = y0 + 1
    i01 = int(img[y0, x1])
    i10 = int(img[y1, x0])
    i11 = int(img[y1, x1])
    gx = 256 - fx
    gy = 256 - fy
    acc = gy * (gx * i00 + fx * i01) + fy * (gx * i10 + fx * i11)
    return (acc + 128) >> 8


@wp.struct
class RingTable:
    """Where every pixel's ring lies, on the device: one argument for the three arrays.

    ``lut`` holds the layout's packed words (``[1, 16]`` uniform, ``[H*W, 3]`` affine,
    ``[H*W, 16]`` exact, unused for radial); ``table`` and ``frame`` are the radial table
    and its 12 frame constants (placeholders for the other layouts).
    """

    lut: wp.array2d(dtype=wp.int32)
    table: wp.array2d(dtype=wp.float32)
    frame: wp.array(dtype=wp.float32)


#: Ring layouts (see :mod:`spherefast_warp.ring`), as compile-time kernel constants.
LAYOUTS = {"uniform": 0, "exact": 1, "affine": 2, "radial": 3}


@wp.func
def ring_words(layout: int, ring: RingTable, x: int, y: int, w: int) -> wp.vec4i:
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
        t = ring.lut[p, 0]
        m0 = ring.lut[p, 1]
        m1 = ring.lut[p, 2]
    if layout == 3:
        words = radial_words(ring.table, ring.frame, x, y)
        t = words[0]
        m0 = words[1]
        m1 = words[2]
    return wp.vec4i(p, t, m0, m1)


@wp.func
def ring_point(layout: int, ring: RingTable, words: wp.vec4i, k: int) -> wp.vec2i:
    """Fixed-point offset (dx_q, dy_q) of ring point ``k`` of the ring at ``words``."""
    if layout < 2:
        q = ring.lut[words[0], k]
        return wp.vec2i(lo16(q), hi16(q))
    return affine_point(words[1], words[2], words[3], k)


@wp.func
def sample_point(
    layout: int,
    ring: RingTable,
    words: wp.vec4i,
    img: wp.array2d(dtype=wp.uint8),
    x: int,
    y: int,
    k: int,
) -> int:
    """Bilinear sample (1/256 units) of ring point ``k`` around pixel (x, y)."""
    q = ring_point(layout, ring, words, k)
    return ring_sample(img, x, y, q[0], q[1])
