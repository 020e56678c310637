"""The sampling-ring look-up table (LUT): where each pixel's 16 FAST samples lie.

All layouts quantise ring offsets to 1/256 pixel. The kernel splits an offset into an
integer base pixel and 8-bit bilinear fractions, so the four bilinear weights are
implied, not stored, and every sample is an exact integer
``s = (sum_i w_i I_i + 128) >> 8`` (intensity in 1/256 units). The kernels and the NumPy
reference in the tests use this same arithmetic, so their decisions agree exactly.

Layouts (the 2010 ETH ASL report's table is 2 x 16 float coordinates plus 4 x 16 float
weights, 384 B/px, ~115 MB at 640x480):

* ``"uniform"`` ("planar", "circle"): one 16-point ring for every pixel, 64 bytes in all.
  A point is one int32 ``(dy_q << 16) | (dx_q & 0xFFFF)``, ``dx_q = round(256 dx)``.
* ``"affine"`` (sphere rings, default): per pixel the ring's least-squares affine form
  ``t + M (cos a_k, sin a_k)``, 6 int16 in 1/256 px packed as 3 int32: **12 B/px**. The
  kernel computes point k as ``t + (M (C_k, S_k) + 2**13) >> 14`` with Q14 integer
  cosines (:func:`affine_offsets` is the same formula in NumPy). Over 16 points the
  fit is the ring's mean and first Fourier harmonic; it differs from the float ring by
  ``max_error_px`` (recorded at build: 0.02-0.07 px for 190-degree lenses at VGA and
  rc = 3, up to ~0.24 px for the strongly growing "lens" ring or a 235-degree lens).
* ``"radial"``: no per-pixel table at all; the kernels compute each pixel's affine words
  from a table over the lens radius (:mod:`spherefast_warp.lut_radial`, ~100 KB).
  Float arithmetic in-kernel: equal to ``"affine"`` up to 1/256 px rounding.
* ``"exact"``: 16 packed points per pixel (64 B/px), the fallback for a ring whose
  affine fit is off by more than :data:`AFFINE_TOL_PX`.

Building: when the lens and ring are radially symmetric (checked numerically) the
per-pixel table is expanded from the radial table in vectorised NumPy (~0.3 s per
megapixel), else the ring function runs at every pixel (float64). Built tables are cached
on disk (:mod:`spherefast_warp.lut_cache`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .camera.base import CameraModel
from .errors import ParameterError
from .kernels.sampling import RING_COS_Q14, RING_SIN_Q14
from .lut_radial import CHECK_PIXELS, RadialTable, affine_ring, build_radial, fit_affine
from .rings import RING_MODES

#: Fixed-point scale of ring offsets (8 fractional bits).
FIXED_ONE = 256
#: Largest ring offset the packed int16 halves can hold, pixels.
MAX_OFFSET_PX = 127.0
#: Largest accepted affine-fit error before falling back to the "exact" layout, pixels.
AFFINE_TOL_PX = 0.25
#: Pixels per LUT-building chunk (bounds the float64 temporaries to ~100 MB).
_CHUNK = 1 << 16
LAYOUT_NAMES = ("auto", "uniform", "affine", "radial", "exact")


def pack_offsets(offsets: np.ndarray) -> np.ndarray:
    """Quantise ``[..., 16, 2]`` float (dx, dy) offsets to packed int32 fixed point."""
    q = np.rint(offsets * FIXED_ONE).astype(np.int64)
    return _pack_pairs(q[..., 0], q[..., 1])


def unpack_offsets(packed: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_offsets`: ``[..., 16]`` int32 -> ``[..., 16, 2]`` int (dx_q, dy_q)."""
    lo, hi = _unpack_pairs(packed)
    return np.stack([lo, hi], axis=-1)


def _pack_pairs(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    packed = ((hi.astype(np.int64) & 0xFFFF) << 16) | (lo.astype(np.int64) & 0xFFFF)
    return packed.astype(np.uint32).view(np.int32)


def _unpack_pairs(packed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(packed).astype(np.int32)
    lo = (p.astype(np.int64) << 48 >> 48).astype(np.int32)
    return lo, p >> 16


def pack_affine(params_px: np.ndarray) -> np.ndarray:
    """``[N, 6]`` float ``(tx, ty, m00, m10, m01, m11)`` pixels -> ``[N, 3]`` int32 words."""
    q = np.clip(np.rint(params_px * FIXED_ONE), -32767, 32767).astype(np.int64)
    return np.stack(
        [_pack_pairs(q[:, 0], q[:, 1]), _pack_pairs(q[:, 2], q[:, 3]),
         _pack_pairs(q[:, 4], q[:, 5])], axis=1,
    )  # fmt: skip


def affine_offsets(words: np.ndarray) -> np.ndarray:
    """``[N, 3]`` affine words -> ``[N, 16, 2]`` int64 (dx_q, dy_q), exactly as the kernel."""
    (tx, ty), (m00, m10), (m01, m11) = (
        tuple(a.astype(np.int64)[:, None] for a in _unpack_pairs(words[:, i])) for i in range(3)
    )
    c, s = RING_COS_Q14[None, :], RING_SIN_Q14[None, :]
    dx = tx + ((m00 * c + m01 * s + 8192) >> 14)
    dy = ty + ((m10 * c + m11 * s + 8192) >> 14)
    return np.stack([dx, dy], axis=-1)


def _affine_inside(idx: np.ndarray, words: np.ndarray, h: int, w: int) -> np.ndarray:
    """:func:`_ring_inside` for affine words, in int32 without the [N, 16, 2] stack."""
    (tx, ty), (m00, m10), (m01, m11) = (_unpack_pairs(words[:, i]) for i in range(3))
    c = RING_COS_Q14.astype(np.int32)[None, :]
    s = RING_SIN_Q14.astype(np.int32)[None, :]
    x = idx % w
    y = idx // w
    ok = np.ones(len(idx), dtype=bool)
    for pos, size, t, a, b in ((x, w, tx, m00, m01), (y, h, ty, m10, m11)):
        d = t[:, None] + ((a[:, None] * c + b[:, None] * s + 8192) >> 14)
        base = d >> 8
        ok &= pos + base.min(axis=1) >= 0
        ok &= pos + (base + ((d & 255) > 0)).max(axis=1) <= size - 1
    return ok


@dataclass(frozen=True)
class RingLUT:
    """A built sampling-ring table for one camera model, ring mode and image size.

    Attributes:
        ring: ring mode name (see :data:`spherefast_warp.rings.RING_MODES`).
        rc: ring radius at the optical axis, pixels.
        k: growth coefficient of the ring mode.
        size_hw: image (height, width) the table was built for.
        packed: int32 words of the layout: ``[1, 16]`` uniform, ``[H*W, 3]`` affine,
            ``[H*W, 16]`` exact, ``[1, 3]`` (unused) radial; row-major pixels.
        mask: ``[H, W]`` uint8, 1 where the pixel is tested (valid ray, whole ring
            inside the image, user mask).
        layout: "uniform", "affine", "radial" or "exact" (module docstring).
        radial: the radial table (for "radial", and whenever it was used to build).
        max_error_px: largest distance between a quantised ring point and the float ring
            of the ring function, over the checked pixels.
        build_s: seconds the build took (0 when loaded from the cache).
    """

    ring: str
    rc: float
    k: float
    size_hw: tuple[int, int]
    packed: np.ndarray
    mask: np.ndarray
    layout: str = "uniform"
    radial: RadialTable | None = field(default=None, repr=False)
    max_error_px: float = 0.0
    build_s: float = 0.0

    @property
    def uniform(self) -> bool:
        return self.layout == "uniform"

    @property
    def nbytes(self) -> int:
        """Bytes of the ring table itself (excluding the 1-byte-per-pixel mask)."""
        if self.layout == "radial":
            assert self.radial is not None
            return self.radial.nbytes
        return int(self.packed.nbytes)

    @property
    def bytes_per_pixel(self) -> float:
        h, w = self.size_hw
        return self.nbytes / float(h * w)

    def offsets_q(self, pixels: np.ndarray | None = None) -> np.ndarray:
        """``[P, 16, 2]`` int64 fixed-point offsets (P = 1 for uniform) of the stored layout."""
        if self.layout in ("uniform", "exact"):
            return unpack_offsets(self.packed).astype(np.int64)
        if self.layout == "affine":
            return affine_offsets(self.packed)
        raise ParameterError("the radial layout has no stored per-pixel offsets")

    @functools.cached_property
    def radius_px(self) -> np.ndarray:
        """``[H, W]`` float32 mean image radius of each pixel's ring (0 if masked)."""
        h, w = self.size_hw
        out = np.zeros(h * w, dtype=np.float32)
        if self.layout == "radial":
            return out.reshape(h, w)
        idx = np.nonzero(self.mask.ravel())[0]
        stored = None if self.layout == "affine" else self.offsets_q()
        for start in range(0, len(idx), _CHUNK):
            part = idx[start : start + _CHUNK]
            if stored is None:
                q = affine_offsets(self.packed[part])
            else:
                q = stored[np.zeros(len(part), np.int64) if self.uniform else part]
            out[part] = np.linalg.norm(q / FIXED_ONE, axis=2).mean(axis=1)
        return out.reshape(h, w)

    def describe(self) -> dict[str, Any]:
        return {
            "ring": self.ring,
            "rc": self.rc,
            "k": self.k,
            "size_hw": list(self.size_hw),
            "layout": self.layout,
            "lut_bytes": self.nbytes,
            "lut_bytes_per_pixel": self.bytes_per_pixel,
            "max_error_px": self.max_error_px,
            "tested_pixels": int(self.mask.sum()),
            "build_s": self.build_s,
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
    layout: str = "auto",
    cache: bool | str | None = None,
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
            affine form is off by more than :data:`AFFINE_TOL_PX`), "affine" (always),
            "radial" (falls back to "affine" where the ring is not radially symmetric)
            or "exact"; see the module docstring.
        cache: None or True: use the disk cache (:mod:`spherefast_warp.lut_cache`;
            ``SPHEREFAST_CACHE_DIR`` moves it, ``=off`` disables it); False: never;
            a path: cache in that folder.

    Raises:
        ParameterError: unknown ring or layout, bad rc/k, or a mask of the wrong shape.

    Example:
        >>> from spherefast_warp import EquidistantModel, build_lut
        >>> cam = EquidistantModel.from_fov(190.0, size_hw=(120, 160))
        >>> build_lut(cam, ring="constant", cache=False).bytes_per_pixel
        12.0
    """
    import time

    from .lut_cache import cache_key, load_cached, store_cached

    ring, k = resolve_ring(ring, k)
    if not (np.isfinite(rc) and 1.0 <= rc <= 32.0):
        raise ParameterError(f"rc must be in 1..32 pixels, got {rc}")
    if not np.isfinite(k) or k < 0:
        raise ParameterError(f"k must be a finite number >= 0, got {k}")
    if layout not in LAYOUT_NAMES:
        raise ParameterError(f"unknown layout {layout!r}; known: {', '.join(LAYOUT_NAMES)}")
    h, w = model.size_hw
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != (h, w):
            raise ParameterError(
                f"mask is {mask.shape[1]}x{mask.shape[0]} but the camera is {w}x{h} (w x h)"
            )
    key = cache_key(model, ring, float(rc), k, mask, layout) if cache is not False else None
    if key is not None:
        hit = load_cached(key, cache)
        if hit is not None:
            return hit
    t0 = time.perf_counter()
    lut = _build(model, ring, float(rc), k, mask, layout)
    lut = _with(lut, build_s=time.perf_counter() - t0)
    if key is not None:
        store_cached(key, cache, lut)
    return lut


def _with(lut: RingLUT, **changes: Any) -> RingLUT:
    import dataclasses

    return dataclasses.replace(lut, **changes)


def _build(model, ring, rc, k, mask, layout) -> RingLUT:
    h, w = model.size_hw
    mode = RING_MODES[ring]
    valid = model.valid_mask().ravel()
    if mask is not None:
        valid &= mask.ravel() != 0
    idx = np.nonzero(valid)[0]
    common = dict(ring=ring, rc=rc, k=k, size_hw=(h, w))
    if mode.uniform or layout == "uniform":
        if not mode.uniform:
            raise ParameterError(f"ring {ring!r} is not uniform: its offsets vary per pixel")
        centre = np.array([[0.0, 0.0]])
        offs, _ = mode.fn(model, centre, rc, k)
        packed = pack_offsets(offs[0] - centre[0])[None, :]
        ok = _ring_inside(idx, unpack_offsets(packed[0])[None].astype(np.int64), h, w)
        return RingLUT(**common, packed=packed, mask=_mask(idx[ok], h, w), layout="uniform")
    radial = None
    if layout != "exact" and len(idx):
        rng = np.random.default_rng(0)
        pick = np.sort(rng.choice(idx, size=min(CHECK_PIXELS, len(idx)), replace=False))
        check_xy = np.stack([pick % w, pick // w], axis=1).astype(np.float64)
        radial = build_radial(model, mode, rc, k, check_xy)
    if radial is not None and layout in ("auto", "affine", "radial"):
        return _from_radial(model, mode, common, idx, radial, check_xy, layout)
    return _from_ring_fn(
        model,
        mode,
        common,
        idx,
        exact=layout == "exact",
        force_affine=layout in ("affine", "radial"),
    )


def _from_radial(model, mode, common, idx, radial: RadialTable, check_xy, layout) -> RingLUT:
    """Expand the radial table to every pixel (or keep it alone, for "radial")."""
    h, w = common["size_hw"]
    words = np.zeros((h * w, 3), dtype=np.int32)
    keep = []
    for start in range(0, len(idx), _CHUNK):
        part = idx[start : start + _CHUNK]
        xy = np.stack([part % w, part // w], axis=1).astype(np.float64)
        params, ok = radial.expand(xy)
        ok &= np.all(np.abs(params) < MAX_OFFSET_PX, axis=1)
        wd = pack_affine(params)
        ok &= _affine_inside(part, wd, h, w)
        words[part[ok]] = wd[ok]
        keep.append(part[ok])
    keep_idx = np.concatenate(keep) if keep else np.zeros(0, np.int64)
    # tolerance against the ring function itself, at the check pixels
    true_xy, true_ok = mode.fn(model, check_xy, common["rc"], common["k"])
    pix = (check_xy[:, 1] * w + check_xy[:, 0]).astype(np.int64)
    sel = true_ok & np.isin(pix, keep_idx)
    err = 0.0
    if sel.any():
        q = affine_offsets(words[pix[sel]]) / FIXED_ONE
        err = float(np.abs(q - (true_xy[sel] - check_xy[sel, None, :])).max())
    if err > AFFINE_TOL_PX and layout == "auto":
        return _from_ring_fn(model, mode, common, idx, exact=True)
    mask = _mask(keep_idx, h, w)
    if layout == "radial":
        dummy = np.zeros((1, 3), np.int32)
        return RingLUT(**common, packed=dummy, mask=mask, layout="radial", radial=radial,
                       max_error_px=err)  # fmt: skip
    return RingLUT(**common, packed=words, mask=mask, layout="affine", radial=radial,
                   max_error_px=err)  # fmt: skip


def _from_ring_fn(model, mode, common, idx, exact: bool, force_affine: bool = False) -> RingLUT:
    """Evaluate the ring function at every tested pixel (float64), chunk by chunk."""
    h, w = common["size_hw"]
    rc, k = common["rc"], common["k"]
    offs_all: list[tuple[np.ndarray, np.ndarray]] = []
    err_aff = 0.0
    for start in range(0, len(idx), _CHUNK):
        part = idx[start : start + _CHUNK]
        centres = np.stack([part % w, part // w], axis=1).astype(np.float64)
        ring_xy, ok = mode.fn(model, centres, rc, k)
        offs = ring_xy - centres[:, None, :]
        ok &= np.all(np.isfinite(offs), axis=(1, 2))
        offs = np.where(np.isfinite(offs), offs, 0.0)
        ok &= np.all(np.abs(offs) <= MAX_OFFSET_PX, axis=(1, 2))
        offs_all.append((part[ok], offs[ok]))
        if not exact and ok.any():
            fit = fit_affine(offs[ok])
            err_aff = max(err_aff, float(np.abs(affine_ring(fit) - offs[ok]).max()))
    exact = exact or (err_aff > AFFINE_TOL_PX and not force_affine)
    width = 16 if exact else 3
    packed = np.zeros((h * w, width), dtype=np.int32)
    keep, err = [], 0.0
    for part, offs in offs_all:
        if exact:
            p = pack_offsets(np.clip(offs, -MAX_OFFSET_PX, MAX_OFFSET_PX))
            q = unpack_offsets(p).astype(np.int64)
        else:
            p = pack_affine(fit_affine(offs))
            q = affine_offsets(p)
        ok = _ring_inside(part, q, h, w)
        packed[part[ok]] = p[ok]
        keep.append(part[ok])
        if ok.any():
            err = max(err, float(np.abs(q[ok] / FIXED_ONE - offs[ok]).max()))
    keep_idx = np.concatenate(keep) if keep else np.zeros(0, np.int64)
    return RingLUT(**common, packed=packed, mask=_mask(keep_idx, h, w),
                   layout="exact" if exact else "affine", max_error_px=err)  # fmt: skip


def _mask(keep: np.ndarray, h: int, w: int) -> np.ndarray:
    out = np.zeros(h * w, dtype=np.uint8)
    out[keep] = 1
    return out.reshape(h, w)


def _ring_inside(idx: np.ndarray, q: np.ndarray, h: int, w: int) -> np.ndarray:
    """True where every bilinear source pixel of every ring point lies inside the image.

    ``q`` is ``[N or 1, 16, 2]`` fixed-point offsets; only each ring's bounding box of
    source pixels is compared, so a uniform ring costs O(1) per pixel.
    """
    x = idx % w
    y = idx // w
    ok = np.ones(len(idx), dtype=bool)
    for axis, pos, size in ((0, x, w), (1, y, h)):
        c = np.ascontiguousarray(q[..., axis], dtype=np.int32)  # [N or 1, 16]
        base = c >> 8
        ok &= pos + base.min(axis=1) >= 0
        ok &= pos + (base + ((c & 255) > 0)).max(axis=1) <= size - 1
    return ok
