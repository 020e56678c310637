"""The sampling-ring look-up table (LUT): 16 fixed-point ring offsets per pixel.

Layout. Each ring point is one int32: the offset from the centre pixel to the sample, in
pixels with 8 fractional bits, packed as ``(dy_q << 16) | (dx_q & 0xFFFF)``
(``dx_q = round(256 * dx)``). The kernel splits it into an integer base pixel and 8-bit
bilinear fractions, so the four bilinear weights are implied, not stored. That is
16 x 4 = 64 bytes per pixel, against the 2010 report's 2 x 16 float coordinates plus
4 x 16 float weights (384 B/px). Ring modes whose offsets are the same for every pixel
("planar", "circle") store a single 16-entry ring: 64 bytes in all.

Samples are exact integers: ``s = (sum_i w_i I_i + 128) >> 8`` with ``w`` the products of
the 8-bit fractions, i.e. intensity in 1/256 units. The kernels and the NumPy reference
in the tests use this same arithmetic, so their segment-test decisions agree exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .camera.base import CameraModel
from .errors import ParameterError
from .rings import RING_MODES

#: Fixed-point scale of ring offsets (8 fractional bits).
FIXED_ONE = 256
#: Largest ring offset the packed int16 halves can hold, pixels.
MAX_OFFSET_PX = 127.0
#: Pixels per LUT-building chunk (bounds the float64 temporaries to ~100 MB).
_CHUNK = 1 << 16


def pack_offsets(offsets: np.ndarray) -> np.ndarray:
    """Quantise ``[..., 16, 2]`` float (dx, dy) offsets to packed int32 fixed point."""
    q = np.rint(offsets * FIXED_ONE).astype(np.int64)
    packed = ((q[..., 1] & 0xFFFF) << 16) | (q[..., 0] & 0xFFFF)
    return packed.astype(np.uint32).view(np.int32)


def unpack_offsets(packed: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_offsets`: ``[..., 16]`` int32 -> ``[..., 16, 2]`` int (dx_q, dy_q)."""
    p = packed.astype(np.int32)
    dx = (p.astype(np.int64) << 48 >> 48).astype(np.int32)
    dy = p >> 16
    return np.stack([dx, dy], axis=-1)


@dataclass(frozen=True)
class RingLUT:
    """A built sampling-ring table for one camera model, ring mode and image size.

    Attributes:
        ring: ring mode name (see :data:`spherefast_warp.rings.RING_MODES`).
        rc: ring radius at the optical axis, pixels.
        k: growth coefficient of the ring mode.
        size_hw: image (height, width) the table was built for.
        packed: ``[P, 16]`` int32 packed fixed-point offsets; P = 1 for uniform rings,
            else H*W (row-major).
        mask: ``[H, W]`` uint8, 1 where the pixel is tested (valid ray, whole ring
            inside the image, user mask).
        radius_px: ``[H, W]`` float32 mean image radius of each pixel's ring (0 if masked).
    """

    ring: str
    rc: float
    k: float
    size_hw: tuple[int, int]
    packed: np.ndarray
    mask: np.ndarray
    radius_px: np.ndarray = field(repr=False)

    @property
    def uniform(self) -> bool:
        return self.packed.shape[0] == 1

    @property
    def nbytes(self) -> int:
        """Bytes of the ring table itself (excluding the 1-byte-per-pixel mask)."""
        return int(self.packed.nbytes)

    @property
    def bytes_per_pixel(self) -> float:
        h, w = self.size_hw
        return self.nbytes / float(h * w)

    def describe(self) -> dict[str, Any]:
        return {
            "ring": self.ring,
            "rc": self.rc,
            "k": self.k,
            "size_hw": list(self.size_hw),
            "lut_bytes": self.nbytes,
            "lut_bytes_per_pixel": self.bytes_per_pixel,
            "tested_pixels": int(self.mask.sum()),
        }


def resolve_ring(ring: str, k: float | None) -> tuple[str, float]:
    if ring not in RING_MODES:
        raise ParameterError(f"unknown ring {ring!r}; known rings: {', '.join(RING_MODES)}")
    mode = RING_MODES[ring]
    return ring, float(mode.default_k if k is None else k)


def build_lut(
    model: CameraModel,
    *,
    ring: str,
    rc: float = 3.0,
    k: float | None = None,
    mask: np.ndarray | None = None,
) -> RingLUT:
    """Build the ring table of ``model`` (vectorised NumPy, float64).

    Args:
        model: the camera model.
        ring: ring mode name.
        rc: ring radius at the optical axis (or image radius for "circle"), pixels.
        k: growth coefficient; None takes the mode's default.
        mask: optional ``[H, W]`` array, non-zero where detection is allowed (e.g. to
            exclude a catadioptric camera's central blind spot).

    Raises:
        ParameterError: unknown ring, bad rc/k, or a mask of the wrong shape.
    """
    ring, k = resolve_ring(ring, k)
    if not (np.isfinite(rc) and 1.0 <= rc <= 32.0):
        raise ParameterError(f"rc must be in 1..32 pixels, got {rc}")
    if not np.isfinite(k) or k < 0:
        raise ParameterError(f"k must be a finite number >= 0, got {k}")
    h, w = model.size_hw
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != (h, w):
            raise ParameterError(
                f"mask is {mask.shape[1]}x{mask.shape[0]} but the camera is {w}x{h} (w x h)"
            )
    mode = RING_MODES[ring]
    valid = model.valid_mask().ravel()
    if mask is not None:
        valid &= mask.ravel() != 0
    idx = np.nonzero(valid)[0]
    if mode.uniform:
        centre = np.array([[0.0, 0.0]])
        offs, _ = mode.fn(model, centre, float(rc), k)
        packed = pack_offsets(offs[0] - centre[0])[None, :]
        q = unpack_offsets(packed[0])  # [16, 2]
        ok = _ring_inside(idx, np.broadcast_to(q, (len(idx), 16, 2)), h, w)
        radius = np.full(len(idx), np.linalg.norm(q / FIXED_ONE, axis=1).mean())
        keep = idx[ok]
        radius = radius[ok]
    else:
        packed = np.zeros((h * w, 16), dtype=np.int32)
        keep_parts, rad_parts = [], []
        for start in range(0, len(idx), _CHUNK):
            part = idx[start : start + _CHUNK]
            centres = np.stack([part % w, part // w], axis=1).astype(np.float64)
            ring_xy, ok = mode.fn(model, centres, float(rc), k)
            offs = ring_xy - centres[:, None, :]
            ok &= np.all(np.isfinite(offs), axis=(1, 2))
            offs = np.where(np.isfinite(offs), offs, 0.0)
            ok &= np.all(np.abs(offs) <= MAX_OFFSET_PX, axis=(1, 2))
            p = pack_offsets(np.clip(offs, -MAX_OFFSET_PX, MAX_OFFSET_PX))
            ok &= _ring_inside(part, unpack_offsets(p), h, w)
            packed[part[ok]] = p[ok]
            keep_parts.append(part[ok])
            rad_parts.append(np.linalg.norm(offs[ok], axis=2).mean(axis=1))
        keep = np.concatenate(keep_parts) if keep_parts else np.zeros(0, np.int64)
        radius = np.concatenate(rad_parts) if rad_parts else np.zeros(0)
    out_mask = np.zeros(h * w, dtype=np.uint8)
    out_mask[keep] = 1
    radius_px = np.zeros(h * w, dtype=np.float32)
    radius_px[keep] = radius
    return RingLUT(
        ring=ring,
        rc=float(rc),
        k=k,
        size_hw=(h, w),
        packed=np.ascontiguousarray(packed),
        mask=out_mask.reshape(h, w),
        radius_px=radius_px.reshape(h, w),
    )


def _ring_inside(idx: np.ndarray, q: np.ndarray, h: int, w: int) -> np.ndarray:
    """True where every bilinear source pixel of every ring point lies inside the image."""
    x = (idx % w)[:, None]
    y = (idx // w)[:, None]
    x0 = x + (q[..., 0] >> 8)
    y0 = y + (q[..., 1] >> 8)
    x1 = x0 + ((q[..., 0] & 255) > 0)
    y1 = y0 + ((q[..., 1] & 255) > 0)
    inside = (x0 >= 0) & (y0 >= 0) & (x1 <= w - 1) & (y1 <= h - 1)
    return inside.all(axis=1)
