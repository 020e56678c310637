"""The sampling-ring look-up table (LUT) and its layouts: each pixel's 16 FAST samples.

Every layout stores the fixed-point words of :mod:`.fixed_point` (1/256 px offsets, so
the bilinear sample is an exact integer on CPU, CUDA and in the NumPy reference). The
2010 ETH ASL report's table is 2 x 16 float coordinates plus 4 x 16 float weights,
384 B/px, ~115 MB at 640x480; the layouts here:

* ``"uniform"`` ("planar", "circle"): one 16-point ring for every pixel, 64 bytes in all.
* ``"affine"`` (sphere rings, default): per pixel the ring's least-squares affine form,
  3 int32 words: **12 B/px**. Over 16 points the fit is the ring's mean and first
  Fourier harmonic; it differs from the float ring by ``max_error_px`` (recorded at
  build: 0.02-0.07 px for 190-degree lenses at VGA and rc = 3, up to ~0.24 px for the
  strongly growing "lens" ring or a 235-degree lens).
* ``"radial"``: no per-pixel table at all; the kernels compute each pixel's affine words
  from a table over the lens radius (:mod:`.radial`, ~100 KB). Float arithmetic
  in-kernel: equal to ``"affine"`` up to 1/256 px rounding.
* ``"exact"``: 16 packed points per pixel (64 B/px), the fallback for a ring whose
  affine fit is off by more than :data:`AFFINE_TOL_PX`.

Building (:func:`build_table`): when the lens and ring are radially symmetric (checked
numerically) the per-pixel table is expanded from the radial table in vectorised NumPy
(~0.3 s per megapixel), else the ring function runs at every pixel (float64).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..camera.base import CameraModel
from ..errors import ParameterError
from .fixed_point import (
    FIXED_ONE,
    MAX_OFFSET_PX,
    RING_COS_Q14,
    RING_SIN_Q14,
    affine_offsets,
    pack_affine,
    pack_offsets,
    unpack_offsets,
    unpack_pairs,
)
from .geometry import RingMode, affine_ring, fit_affine
from .radial import CHECK_PIXELS, RadialTable, build_radial

#: Largest accepted affine-fit error before falling back to the "exact" layout, pixels.
AFFINE_TOL_PX = 0.25
#: Pixels per LUT-building chunk (bounds the float64 temporaries to ~100 MB).
_CHUNK = 1 << 16
LAYOUT_NAMES = ("auto", "uniform", "affine", "radial", "exact")


@dataclass(frozen=True)
class RingLUT:
    """A built sampling-ring table for one camera model, ring mode and image size.

    Attributes:
        ring: ring mode name (see :data:`spherefast_warp.ring.RING_MODES`).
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


def build_table(
    model: CameraModel,
    mode: RingMode,
    rc: float,
    k: float,
    mask: np.ndarray | None,
    layout: str,
) -> RingLUT:
    """Build the table of ``mode`` for ``model``; no cache, no argument checks.

    :func:`spherefast_warp.ring.build_lut` validates the arguments (``layout`` one of
    :data:`LAYOUT_NAMES`, ``mask`` of the model's size) and caches the result.

    Raises:
        ParameterError: ``layout="uniform"`` for a ring whose offsets vary per pixel.
    """
    h, w = model.size_hw
    valid = model.valid_mask().ravel()
    if mask is not None:
        valid &= mask.ravel() != 0
    idx = np.nonzero(valid)[0]
    common: dict[str, Any] = dict(ring=mode.name, rc=rc, k=k, size_hw=(h, w))
    if mode.uniform or layout == "uniform":
        if not mode.uniform:
            raise ParameterError(f"ring {mode.name!r} is not uniform: its offsets vary per pixel")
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
    if layout == "radial":
        words, layout_out = np.zeros((1, 3), np.int32), "radial"
    else:
        layout_out = "affine"
    return RingLUT(
        **common,
        packed=words,
        mask=_mask(keep_idx, h, w),
        layout=layout_out,
        radial=radial,
        max_error_px=err,
    )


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
    return RingLUT(
        **common,
        packed=packed,
        mask=_mask(keep_idx, h, w),
        layout="exact" if exact else "affine",
        max_error_px=err,
    )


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


def _affine_inside(idx: np.ndarray, words: np.ndarray, h: int, w: int) -> np.ndarray:
    """:func:`_ring_inside` for affine words, in int32 without the [N, 16, 2] stack."""
    (tx, ty), (m00, m10), (m01, m11) = (unpack_pairs(words[:, i]) for i in range(3))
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
