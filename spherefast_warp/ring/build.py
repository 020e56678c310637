"""``build_lut``: the checked, cached entry point of the ring package.

The stages run one way: a ring geometry (:mod:`.geometry`) gives float offsets, the
layout builder (:mod:`.layouts`, with :mod:`.radial` and :mod:`.fixed_point`) encodes
them, and the disk cache (:mod:`.cache`) stores the result under a key of everything
that determined it.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..camera.base import CameraModel
from ..errors import ParameterError
from ..masks import check_mask
from .cache import CacheArg, LutCache, cache_key
from .geometry import RING_MODES
from .layouts import LAYOUT_NAMES, RingLUT, build_table


def resolve_ring(ring: str, k: float | None) -> tuple[str, float]:
    """``(ring, k)`` with ``k`` defaulted from the ring mode.

    Raises:
        ParameterError: ``ring`` is not a registered ring mode.
    """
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
    layout: str = "auto",
    cache: CacheArg = None,
) -> RingLUT:
    """Build (or load from the disk cache) the ring table of ``model``.

    Args:
        model: the camera model.
        ring: ring mode name.
        rc: ring radius at the optical axis (or image radius for "circle"), pixels.
        k: growth coefficient; None takes the mode's default.
        mask: optional ``[H, W]`` array, non-zero where detection is allowed (e.g. to
            exclude a catadioptric camera's central blind spot).
        layout: "auto" (uniform for uniform rings, else "affine", or "exact" where the
            affine form is off by more than ``AFFINE_TOL_PX``), "affine" (always),
            "radial" (falls back to "affine" where the ring is not radially symmetric)
            or "exact"; see :mod:`spherefast_warp.ring.layouts`.
        cache: None or True: use the disk cache (:mod:`spherefast_warp.ring.cache`;
            ``SPHEREFAST_CACHE_DIR`` moves it, ``=off`` disables it,
            ``SPHEREFAST_CACHE_MAX_MB`` caps it); False: never; a path: cache in that
            folder.

    Raises:
        ParameterError: unknown ring or layout, bad rc/k, a mask of the wrong shape, or
            a ``SPHEREFAST_CACHE_MAX_MB`` that is not a number.

    Example:
        >>> from spherefast_warp import EquidistantModel, build_lut
        >>> cam = EquidistantModel.from_fov(190.0, size_hw=(120, 160))
        >>> build_lut(cam, ring="constant", cache=False).bytes_per_pixel
        12.0
    """
    ring, k = resolve_ring(ring, k)
    if not (np.isfinite(rc) and 1.0 <= rc <= 32.0):
        raise ParameterError(f"rc must be in 1..32 pixels, got {rc}")
    if not np.isfinite(k) or k < 0:
        raise ParameterError(f"k must be a finite number >= 0, got {k}")
    if layout not in LAYOUT_NAMES:
        raise ParameterError(f"unknown layout {layout!r}; known: {', '.join(LAYOUT_NAMES)}")
    h, w = model.size_hw
    if mask is not None:
        mask = check_mask(mask, (h, w))
    store = LutCache.open(cache)
    if store is None:
        return _timed_build(model, ring, float(rc), k, mask, layout)
    key = cache_key(model, ring, float(rc), k, mask, layout)
    lut = store.load(key)
    if lut is None:
        lut = _timed_build(model, ring, float(rc), k, mask, layout)
        store.store(key, lut)
    return lut


def _timed_build(model, ring, rc, k, mask, layout) -> RingLUT:
    t0 = time.perf_counter()
    lut = build_table(model, RING_MODES[ring], rc, k, mask, layout)
    return dataclasses.replace(lut, build_s=time.perf_counter() - t0)
