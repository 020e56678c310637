"""Fixed-point bilinear sampling of one ring point (see :mod:`spherefast_warp.lut`)."""

from __future__ import annotations

import warp as wp


@wp.func
def ring_sample(
    img: wp.array2d(dtype=wp.uint8), x: int, y: int, packed: int, w: int, h: int
) -> int:
    """Intensity (1/256 units) at pixel (x, y) + the packed fixed-point offset.

    The four bilinear weights are products of the offset's 8-bit fractions, so the
    result is an exact integer: identical on CPU, CUDA and in the NumPy reference.
    """
    dxq = (packed << 16) >> 16  # sign-extend the low half
    dyq = packed >> 16
    fx = dxq & 255
    fy = dyq & 255
    x0 = x + (dxq >> 8)
    y0 = y + (dyq >> 8)
    # A zero fraction needs no right/lower neighbour: clamping keeps that read in bounds.
    x1 = wp.min(x0 + 1, w - 1)
    y1 = wp.min(y0 + 1, h - 1)
    i00 = int(img[y0, x0])
    i01 = int(img[y0, x1])
    i10 = int(img[y1, x0])
    i11 = int(img[y1, x1])
    gx = 256 - fx
    gy = 256 - fy
    acc = gy * (gx * i00 + fx * i01) + fy * (gx * i10 + fx * i11)
    return (acc + 128) >> 8


@wp.func
def ring_offset(packed: int) -> wp.vec2:
    """The packed offset as float pixels (dx, dy)."""
    dxq = (packed << 16) >> 16
    dyq = packed >> 16
    return wp.vec2(float(dxq) / 256.0, float(dyq) / 256.0)
