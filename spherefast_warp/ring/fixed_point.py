"""The fixed-point words every ring layout is stored in (pure NumPy; the kernels decode them).

Ring offsets are quantised to 1/256 pixel (:data:`FIXED_ONE`). The kernel splits an offset
into an integer base pixel and 8-bit bilinear fractions, so the four bilinear weights are
implied, not stored, and every sample is an exact integer ``s = (sum_i w_i I_i + 128) >> 8``
(intensity in 1/256 units). Two word formats:

* a **point** is one int32 ``(dy_q << 16) | (dx_q & 0xFFFF)``, ``dx_q = round(256 dx)``
  (:func:`pack_offsets`);
* an **affine ring** ``t + M (cos a_k, sin a_k)`` is 6 int16 in 1/256 px packed as 3 int32
  ``t = (tx, ty)``, ``m0 = (m00, m10)``, ``m1 = (m01, m11)`` (:func:`pack_affine`); point
  ``k`` is ``t + (m0 * C_k + m1 * S_k + 2**13) >> 14`` with the Q14 integer cosines
  :data:`RING_COS_Q14`, :data:`RING_SIN_Q14` (:func:`affine_offsets`).

``spherefast_warp.kernels.sampling`` builds its Warp constants from these same tables, so the
kernels, the builder and the NumPy reference of the tests use one arithmetic and agree
exactly.
"""

from __future__ import annotations

import numpy as np

from .geometry import RING_ANGLES

#: Fixed-point scale of ring offsets (8 fractional bits).
FIXED_ONE = 256
#: Largest ring offset the packed int16 halves can hold, pixels.
MAX_OFFSET_PX = 127.0
#: Q14 fixed-point cosine / sine of the 16 ring angles (exact integers).
RING_COS_Q14 = np.rint(16384 * np.cos(RING_ANGLES)).astype(np.int64)
RING_SIN_Q14 = np.rint(16384 * np.sin(RING_ANGLES)).astype(np.int64)


def pack_offsets(offsets: np.ndarray) -> np.ndarray:
    """Quantise ``[..., 16, 2]`` float (dx, dy) offsets to packed int32 fixed point."""
    q = np.rint(offsets * FIXED_ONE).astype(np.int64)
    return pack_pairs(q[..., 0], q[..., 1])


def unpack_offsets(packed: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_offsets`: ``[..., 16]`` int32 -> ``[..., 16, 2]`` int (dx_q, dy_q)."""
    lo, hi = unpack_pairs(packed)
    return np.stack([lo, hi], axis=-1)


def pack_pairs(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Two int16-range integer arrays -> int32 words ``(hi << 16) | (lo & 0xFFFF)``."""
    packed = ((hi.astype(np.int64) & 0xFFFF) << 16) | (lo.astype(np.int64) & 0xFFFF)
    return packed.astype(np.uint32).view(np.int32)


def unpack_pairs(packed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """int32 words -> their signed (low, high) int16 halves, as int32."""
    p = np.asarray(packed).astype(np.int32)
    lo = (p.astype(np.int64) << 48 >> 48).astype(np.int32)
    return lo, p >> 16


def pack_affine(params_px: np.ndarray) -> np.ndarray:
    """``[N, 6]`` float ``(tx, ty, m00, m10, m01, m11)`` pixels -> ``[N, 3]`` int32 words."""
    q = np.clip(np.rint(params_px * FIXED_ONE), -32767, 32767).astype(np.int64)
    words = [pack_pairs(q[:, i], q[:, i + 1]) for i in (0, 2, 4)]
    return np.stack(words, axis=1)


def affine_offsets(words: np.ndarray) -> np.ndarray:
    """``[N, 3]`` affine words -> ``[N, 16, 2]`` int64 (dx_q, dy_q), exactly as the kernel."""
    (tx, ty), (m00, m10), (m01, m11) = (
        tuple(a.astype(np.int64)[:, None] for a in unpack_pairs(words[:, i])) for i in range(3)
    )
    c, s = RING_COS_Q14[None, :], RING_SIN_Q14[None, :]
    dx = tx + ((m00 * c + m01 * s + 8192) >> 14)
    dy = ty + ((m10 * c + m11 * s + 8192) >> 14)
    return np.stack([dx, dy], axis=-1)
