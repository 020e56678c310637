"""Edge-response rejection: a second-moment (structure tensor) test on the sphere patch.

FAST's segment test also fires beside edges: rarely on a blurred straight edge (the arc
test needs more than half the ring on one side), more on curved edges (inside a blob, along
a bent board edge), on edges aliased into staircases and on texture. A corner has
intensity gradients in two directions, an edge in one. The test measures the gradients on
the ring's own patch of the tangent plane, so the lens's squeeze at the rim is undone:

* the patch's axes are the ring's: with ``p_k`` the fixed-point offset of ring point
  ``k``, ``e1 = (p4 - p12) / 2`` and ``e2 = (p0 - p8) / 2`` are the images of the tangent
  plane's unit vectors (one ring radius) at the pixel (exact for the affine and radial
  layouts, the ring's best affine fit for the exact layout, a pixel circle for "circle");
* a 4 x 4 grid of bilinear samples at tangent-plane positions ``(u, v) / 4`` ring radii,
  ``u, v`` in ``{-3, -1, 1, 3}`` (half a ring radius apart), centred on the pixel: FAST
  fires within a pixel or two of a corner's apex, and the window (1.5 ring radii wide)
  holds the apex and both of its edges. The decision depends on the image and the pixel
  only, not on the threshold or the passing arc, so a keypoint's score keeps its meaning
  (it is a corner at every threshold below it). A window moved 3/4 of the way to the
  arc's middle point lost 7-14 % of the L-corners of small squares at ``edge = 0.05``
  (``tests/test_camera_models.py``): it saw one edge of the corner only;
* 3 x 3 gradients ``(g_u, g_v)`` of its 2 x 2 cells (sums of the cell's two differences
  along each axis) give the tensor ``[[A, B], [B, C]] = sum [[g_u^2, g_u g_v], [g_u g_v,
  g_v^2]]``.

A detection is kept when the tensor's eigenvalue ratio ``l_min / l_max >= edge``. Since
``4 det / trace^2 = 4 r / (1 + r)^2`` grows with the ratio ``r`` on [0, 1], that is
``4 (AC - B^2) >= K trace^2`` with ``K = 4 edge / (1 + edge)^2``: no square root, no
division. Everything is integer: samples in 1/4 grey level (the 1/256 sample shifted by 6),
the tensor and the comparison in int64 (bounded below), ``K`` in 1/1024 (:func:`edge_k`),
so CPU, CUDA and the NumPy reference give the same decision.

Bounds: a 1/4-grey sample is <= 1020, a gradient <= 2040, each of A, C <= 9 * 2040^2 <
2^26, trace^2 < 2^53, times K <= 1024 < 2^63.

References: C. Harris and M. Stephens, "A combined corner and edge detector", 1988;
J. Shi and C. Tomasi, "Good features to track", CVPR 1994 (the eigenvalue criterion);
E. Rosten and T. Drummond, ECCV 2006 (FAST's edge responses).
"""

from __future__ import annotations

import warp as wp

from .sampling import RingTable, ring_point, ring_words

#: Fixed-point scale of :func:`edge_k`.
EDGE_Q = 1024
_FOUR_Q = wp.constant(wp.int64(4 * EDGE_Q))

mat44i = wp.types.matrix(shape=(4, 4), dtype=wp.int32)


def edge_k(edge: float) -> int:
    """``round(1024 * 4 edge / (1 + edge)^2)``: the kernels' form of the ratio ``edge``.

    0 turns the test off (no samples are read). ``edge`` must lie in [0, 1].
    """
    e = float(edge)
    if not 0.0 <= e <= 1.0:
        raise ValueError(f"edge must lie in [0, 1], got {edge!r}")
    return int(round(EDGE_Q * 4.0 * e / (1.0 + e) ** 2))


@wp.func
def clamped_sample(img: wp.array2d(dtype=wp.uint8), x: int, y: int, dxq: int, dyq: int) -> int:
    """Bilinear sample (1/256 units) at (x, y) + (dxq, dyq) / 256, reads clamped to the image.

    The grid's corners lie 1.06 ring radii out, past the ring, so unlike the ring's
    samples its reads are clamped.
    """
    h = img.shape[0]
    w = img.shape[1]
    fx = dxq & 255
    fy = dyq & 255
    x0 = x + (dxq >> 8)
    y0 = y + (dyq >> 8)
    xa = wp.clamp(x0, 0, w - 1)
    xb = wp.clamp(x0 + 1, 0, w - 1)
    ya = wp.clamp(y0, 0, h - 1)
    yb = wp.clamp(y0 + 1, 0, h - 1)
    gx = 256 - fx
    gy = 256 - fy
    acc = gy * (gx * int(img[ya, xa]) + fx * int(img[ya, xb])) + fy * (
        gx * int(img[yb, xa]) + fx * int(img[yb, xb])
    )
    return (acc + 128) >> 8


@wp.func
def edge_keeps(
    layout: int,
    ring: RingTable,
    img: wp.array2d(dtype=wp.uint8),
    x: int,
    y: int,
    k: int,
) -> bool:
    """True when the corner at (x, y) passes the edge test with ``K = k / 1024`` (see the
    module docstring); always True for ``k == 0``."""
    if k == 0:
        return True
    w = img.shape[1]
    words = ring_words(layout, ring, x, y, w)
    p0 = ring_point(layout, ring, words, 0)
    p4 = ring_point(layout, ring, words, 4)
    p8 = ring_point(layout, ring, words, 8)
    p12 = ring_point(layout, ring, words, 12)
    e1x = p4[0] - p12[0]  # 2 e1 and 2 e2, in 1/256 px
    e1y = p4[1] - p12[1]
    e2x = p0[0] - p8[0]
    e2y = p0[1] - p8[1]
    s = mat44i()
    for j in range(4):
        v = 2 * j - 3
        for i in range(4):
            u = 2 * i - 3
            dx = (e1x * u + e2x * v) >> 3
            dy = (e1y * u + e2y * v) >> 3
            s[j, i] = clamped_sample(img, x, y, dx, dy) >> 6
    sa = wp.int64(0)
    sb = wp.int64(0)
    sc = wp.int64(0)
    for j in range(3):
        for i in range(3):
            gu = wp.int64(s[j, i + 1] - s[j, i] + s[j + 1, i + 1] - s[j + 1, i])
            gv = wp.int64(s[j + 1, i] - s[j, i] + s[j + 1, i + 1] - s[j, i + 1])
            sa += gu * gu
            sb += gu * gv
            sc += gv * gv
    tr = sa + sc
    return _FOUR_Q * (sa * sc - sb * sb) >= wp.int64(k) * tr * tr
