"""Sampling rings and their look-up tables, built one way:

ring geometry (:mod:`.geometry`, float64) -> fixed-point words (:mod:`.fixed_point`) and
the radial table (:mod:`.radial`) -> layouts (:mod:`.layouts`: :class:`RingLUT`) -> disk
cache (:mod:`.cache`) -> :func:`build_lut` (:mod:`.build`). Pure NumPy: the Warp kernels
decode what is built here, never the other way round.
"""

from .build import build_lut, resolve_ring
from .cache import DEFAULT_MAX_MB, CacheInfo, cache_clear, cache_dir, cache_info
from .fixed_point import (
    FIXED_ONE,
    MAX_OFFSET_PX,
    RING_COS_Q14,
    RING_SIN_Q14,
    affine_offsets,
    pack_affine,
    pack_offsets,
    unpack_offsets,
)
from .geometry import (
    PLANAR_OFFSETS,
    RING_ANGLES,
    RING_MODES,
    RingMode,
    affine_ring,
    fit_affine,
    register_ring,
    sphere_ring,
)
from .layouts import AFFINE_TOL_PX, LAYOUT_NAMES, RingLUT
from .radial import RadialTable, build_radial

__all__ = [
    "AFFINE_TOL_PX",
    "DEFAULT_MAX_MB",
    "FIXED_ONE",
    "LAYOUT_NAMES",
    "MAX_OFFSET_PX",
    "PLANAR_OFFSETS",
    "RING_ANGLES",
    "RING_COS_Q14",
    "RING_MODES",
    "RING_SIN_Q14",
    "CacheInfo",
    "RadialTable",
    "RingLUT",
    "RingMode",
    "affine_offsets",
    "affine_ring",
    "build_lut",
    "build_radial",
    "cache_clear",
    "cache_dir",
    "cache_info",
    "fit_affine",
    "pack_affine",
    "pack_offsets",
    "register_ring",
    "resolve_ring",
    "sphere_ring",
    "unpack_offsets",
]
