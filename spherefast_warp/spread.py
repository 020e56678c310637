"""Spreading the ``max_keypoints`` budget over the field of view: the cells and their size.

``spread`` (a per-frame option, :class:`~spherefast_warp.config.DetectorConfig`) decides
how a detection with more corners than ``max_keypoints`` picks the ones it keeps:

* ``"top"``: the best scores of the whole image (the default);
* ``"grid"``: square pixel cells, as ORB-SLAM buckets its keypoints (Mur-Artal et al.,
  "ORB-SLAM", T-RO 2015);
* ``"sphere"``: HEALPix cells of equal solid angle on the unit sphere (Gorski et al.,
  "HEALPix", ApJ 622, 2005), in the RING scheme with the optical axis at the north pole.
  A cell near the rim of a fisheye covers as much of the scene as one at the centre,
  where a pixel cell near the rim covers far more.

The rule that shares the budget among the cells, and its device implementation, are in
:mod:`spherefast_warp.kernels.spread`. This module sizes the cells: ``spread_cells``
(0: :func:`auto_cells`) is the number of cells wanted over the detector's valid field of
view (the pixels of its ring table's mask), so a narrow lens gets cells as small as its
view needs and the buffers hold the cells in view only (:class:`SpreadField`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .camera.base import CameraModel
from .errors import ParameterError
from .kernels.spread import MODES

#: ``spread_cells=0``: one cell per this many keypoints of the budget.
AUTO_KEYPOINTS_PER_CELL = 4
#: ... and never smaller than this many valid pixels a cell (8 x 8).
MIN_CELL_PIXELS = 64
#: Margin (pixels) around the valid region for the cells a keypoint may fall in: the apex
#: shift moves a corner up to 1.5 ring offsets (config's apex_shift range) off the pixel
#: that fired, and the merge averages such positions.
CELL_MARGIN_PX = 6
#: Blocks per image side (at most) of the field's solid-angle sum.
SOLID_ANGLE_BLOCKS = 512
#: Largest HEALPix resolution: 12 nside^2 must stay an int32 on the device.
MAX_NSIDE = 8192


@dataclass(frozen=True)
class SpreadPlan:
    """The cells of one frame's spread, as the kernels read them.

    Attributes:
        mode: ``"top"``, ``"grid"`` or ``"sphere"``.
        cells: cells wanted over the valid field of view (resolved ``spread_cells``).
        nside: HEALPix resolution (sphere; else 0).
        grid_px: side of a pixel cell (grid; else 0).
        grid_w: pixel cells per image row (grid; else 0).
        ncells: cell indices the buffers hold (0 .. ncells - 1).
    """

    mode: str
    cells: int
    nside: int = 0
    grid_px: int = 0
    grid_w: int = 0
    ncells: int = 1

    @property
    def mode_index(self) -> int:
        return MODES.index(self.mode)


def auto_cells(max_keypoints: int, valid_pixels: int) -> int:
    """``spread_cells=0``: one cell per :data:`AUTO_KEYPOINTS_PER_CELL` keypoints of the
    budget, at most one per :data:`MIN_CELL_PIXELS` valid pixels, at least 1."""
    return max(1, min(max_keypoints // AUTO_KEYPOINTS_PER_CELL, valid_pixels // MIN_CELL_PIXELS))


def healpix_ring(nside: int, bearings: np.ndarray) -> np.ndarray:
    """RING-scheme HEALPix index ``[N]`` int64 of directions ``[N, 3]`` (any length > 0).

    The same float64 arithmetic as HEALPix C++ ``vec2pix`` (and the device's
    :func:`~spherefast_warp.kernels.spread.healpix_ring`); ``healpy.vec2pix(nside, x,
    y, z)`` gives the same cells. ``nside`` may be any positive integer (RING scheme).

    Example:
        >>> healpix_ring(1, np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))
        array([0, 4, 8])
    """
    v = np.asarray(bearings, dtype=np.float64).reshape(-1, 3)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    xl = 1.0 / np.sqrt(x * x + y * y + z * z)
    phi = np.where((x == 0) & (y == 0), 0.0, np.arctan2(y, x))
    nz = z * xl
    za = np.abs(nz)
    tt = phi * (2.0 / math.pi)
    neg = np.fmod(tt, 4.0) + 4.0
    tt = np.where(tt < 0, np.where(neg == 4.0, 0.0, neg), np.where(tt >= 4.0, np.fmod(tt, 4.0), tt))
    n = int(nside)
    out = np.empty(v.shape[0], np.int64)
    eq = za <= 2.0 / 3.0
    # equatorial belt
    t1 = n * (0.5 + tt[eq])
    t2 = n * nz[eq] * 0.75
    jp = (t1 - t2).astype(np.int64)
    jm = (t1 + t2).astype(np.int64)
    ir = n + 1 + jp - jm
    kshift = 1 - (ir & 1)
    ip = ((jp + jm - n + kshift + 1 + 8 * n) >> 1) % (4 * n)
    out[eq] = 2 * n * (n - 1) + (ir - 1) * 4 * n + ip
    # polar caps
    cap = ~eq
    ttc, zac = tt[cap], za[cap]
    tp = ttc - ttc.astype(np.int64)
    sth = np.sqrt(x[cap] ** 2 + y[cap] ** 2) * xl[cap]
    tmp = np.where(zac > 0.99, n * sth / np.sqrt((1.0 + zac) / 3.0), n * np.sqrt(3.0 * (1.0 - zac)))
    jp = (tp * tmp).astype(np.int64)
    jm = ((1.0 - tp) * tmp).astype(np.int64)
    ir = jp + jm + 1
    ip = (ttc * ir).astype(np.int64) % (4 * ir)
    out[cap] = np.where(nz[cap] > 0, 2 * ir * (ir - 1) + ip, 12 * n * n - 2 * ir * (ir + 1) + ip)
    return out


def block_solid_angles(model: CameraModel, block: int = 1) -> np.ndarray:
    """Solid angle (steradians) of every ``block x block`` pixel block ``[ceil(H / block),
    ceil(W / block)]`` (1: of every pixel), from the bearings of its four corners (two
    spherical triangles, Van Oosterom & Strackee 1983); NaN where a corner has no valid
    bearing. Blocks at the right and bottom edges reach past the image when ``block``
    does not divide its size."""
    h, w = model.size_hw
    bh, bw = -(-h // block), -(-w // block)
    xs, ys = np.meshgrid(np.arange(bw + 1) * block - 0.5, np.arange(bh + 1) * block - 0.5)
    b, ok = model.unproject(np.stack([xs.ravel(), ys.ravel()], axis=1))
    b = np.where(ok[:, None], b, np.nan).reshape(bh + 1, bw + 1, 3)
    a, bb, c, d = b[:-1, :-1], b[:-1, 1:], b[1:, 1:], b[1:, :-1]

    def tri(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        num = np.abs(np.einsum("...i,...i", p, np.cross(q, r)))
        den = 1.0 + np.einsum("...i,...i", p, q) + np.einsum("...i,...i", q, r)
        den = den + np.einsum("...i,...i", r, p)
        return 2.0 * np.arctan2(num, den)

    return tri(a, bb, c) + tri(a, c, d)


class SpreadField:
    """The valid field of view of one ring table, as the spread's cells see it.

    Args:
        model: the camera model.
        mask: ``[H, W]`` bool, the pixels where a corner can be found (the ring table's).

    Attributes:
        valid_pixels: pixels of ``mask``.
        solid_angle: solid angle of ``mask`` in steradians.
    """

    def __init__(self, model: CameraModel, mask: np.ndarray) -> None:
        self.model = model
        self.size_hw = (int(model.size_hw[0]), int(model.size_hw[1]))
        self.mask = np.asarray(mask, dtype=bool)
        self.valid_pixels = int(self.mask.sum())
        # blocks of at most ~512 x 512 (a 2880 px lens: 6 x 6 pixels), weighted by the
        # share of their pixels in the mask
        h, w = self.size_hw
        block = max(1, -(-max(h, w) // SOLID_ANGLE_BLOCKS))
        omega = block_solid_angles(model, block)
        pad = np.zeros((omega.shape[0] * block, omega.shape[1] * block))
        pad[:h, :w] = self.mask
        share = pad.reshape(omega.shape[0], block, omega.shape[1], block).mean(axis=(1, 3))
        self.solid_angle = float(np.nansum(np.where(share > 0, omega * share, 0.0)))
        # where a keypoint may land: the mask grown by the margin; its largest HEALPix
        # index lies on its outline (the index grows with the angle from the axis)
        k = 2 * CELL_MARGIN_PX + 1
        grown = cv2.dilate(self.mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        grown &= model.valid_mask()  # beyond it a bearing means nothing (cells_of clamps)
        outline = grown & ~(cv2.erode(grown.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
        ys, xs = np.nonzero(outline | (grown & _border(self.size_hw)))
        b, ok = model.unproject(np.stack([xs, ys], axis=1).astype(np.float64))
        self._outline = b[ok]
        self._plans: dict[tuple[str, int], SpreadPlan] = {}

    def plan(self, mode: str, spread_cells: int, max_keypoints: int) -> SpreadPlan:
        """The cells of ``mode`` for ``spread_cells`` (0: :func:`auto_cells`).

        Raises:
            ParameterError: ``mode`` is not one of top, grid, sphere.
        """
        if mode not in MODES:
            raise ParameterError(f"spread must be one of {', '.join(MODES)}, got {mode!r}")
        cells = spread_cells or auto_cells(max_keypoints, self.valid_pixels)
        key = (mode, cells)
        hit = self._plans.get(key)
        if hit is not None:
            return hit
        h, w = self.size_hw
        if mode == "top":
            plan = SpreadPlan("top", cells)
        elif mode == "grid":
            px = max(1, round(math.sqrt(self.valid_pixels / cells)))
            gw = -(-w // px)
            plan = SpreadPlan("grid", cells, grid_px=px, grid_w=gw, ncells=gw * -(-h // px))
        else:
            nside = round(math.sqrt(cells * 4.0 * math.pi / (12.0 * self.solid_angle)))
            nside = min(max(1, nside), MAX_NSIDE)
            top = int(healpix_ring(nside, self._outline).max()) if len(self._outline) else 0
            plan = SpreadPlan("sphere", cells, nside=nside, ncells=min(top + 1, 12 * nside**2))
        if len(self._plans) < 64:
            self._plans[key] = plan
        return plan

    def cells_of(self, plan: SpreadPlan, xy: np.ndarray, bearings: np.ndarray) -> np.ndarray:
        """The cell ``[N]`` of each keypoint, as the device assigns it (grid: from the
        pixel position, clamped to the image; sphere: from the bearing), clamped below
        ``plan.ncells``; for evaluation and tests."""
        h, w = self.size_hw
        if plan.mode == "grid":
            x = np.clip(np.asarray(xy, np.float32)[:, 0], 0, w - 1).astype(np.int64)
            y = np.clip(np.asarray(xy, np.float32)[:, 1], 0, h - 1).astype(np.int64)
            c = (y // plan.grid_px) * plan.grid_w + x // plan.grid_px
        elif plan.mode == "sphere":
            c = healpix_ring(plan.nside, bearings)
        else:
            return np.zeros(len(xy), np.int64)
        return np.clip(c, 0, plan.ncells - 1)

    def cells_in_view(self, plan: SpreadPlan) -> int:
        """How many of ``plan``'s cells hold at least one pixel of the valid field."""
        ys, xs = np.nonzero(self.mask)
        xy = np.stack([xs, ys], axis=1).astype(np.float64)
        b = self.model.unproject(xy)[0] if plan.mode == "sphere" else np.zeros((len(xy), 3))
        return int(np.unique(self.cells_of(plan, xy, b)).size)


def _border(size_hw: tuple[int, int]) -> np.ndarray:
    """The image's outermost pixels (a mask grown past the image ends there)."""
    h, w = size_hw
    b = np.zeros((h, w), bool)
    b[0, :] = b[-1, :] = b[:, 0] = b[:, -1] = True
    return b
