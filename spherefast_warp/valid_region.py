"""The valid region of a camera: the pixels that see the scene, and the detection mask.

Corners found where the scene meets a fisheye's black border, or a catadioptric camera's
blind spot, are not in the world: the sampling ring of a pixel near the border reads the
border. The valid region keeps detection away from it, with no file from the user:

* from the **calibration**: the pixels whose ray lies in the model's valid field of view
  and whose pixel -> ray -> pixel round trip holds (:func:`calibration_region`). For an
  ideal lens that is the image circle; an OCamCalib polynomial covers the whole frame;
* from the **frames**: the image circle and a catadioptric blind spot fitted to the first
  frames (:func:`spherefast_warp.image_circle.fit_image_circle`), then checked against the
  calibration: the circle's centre must lie near the principal point, its radius must
  fall between half the model's widest incidence and the calibrated field of view.
  A fit that disagrees is dropped, and the region falls back to the calibration alone;
* a **user** mask, when given, wins and is used exactly as given.

The detection mask is the region shrunk by the ring's reach plus a margin (half the width
of the rim's grey-level fall-off, which also holds a sample's bilinear neighbour), so that
no ring sample reads the border. :class:`~spherefast_warp.region_tracker.ValidRegionTracker`
keeps the region current on a live stream: it refits over the first frames and re-checks
the rim cheaply every N frames.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from .blind_spot import BlindSpot
from .camera.base import CameraModel
from .errors import ParameterError
from .image_circle import Circle, fit_image_circle
from .masks import check_mask
from .ring import FIXED_ONE, RingLUT, affine_offsets, pack_affine, unpack_offsets

#: Default reach of the sampling ring, pixels: the default rings (``shape`` rc 3 for
#: fast9, ``circle`` rc 3.75 for fast12) reach at most about 4.2 px from the centre.
DEFAULT_RING_RADIUS_PX = 4.2
#: Largest pixel -> ray -> pixel round-trip error of a valid pixel, pixels.
ROUND_TRIP_PX = 0.5
#: A fitted circle's centre may lie this far from the principal point: this fraction of
#: its radius plus :data:`CENTRE_TOLERANCE_PX` (real lenses: up to 3 %).
CENTRE_TOLERANCE = 0.05
CENTRE_TOLERANCE_PX = 4.0
#: The image circle lies at no less than this fraction of the model's widest incidence.
MIN_RIM_INCIDENCE = 0.5
#: Fraction of a fitted circle's in-frame arc that may lie outside the calibrated region.
MAX_ARC_OUTSIDE = 0.05
#: Width assumed for a border of unknown sharpness (the calibration's), pixels.
DEFAULT_EDGE_PX = 2.0


def calibration_region(model: CameraModel, *, round_trip_px: float = ROUND_TRIP_PX) -> np.ndarray:
    """``[H, W]`` bool: pixels inside the model's valid field of view whose round trip
    (unproject, then project) lands within ``round_trip_px`` of the pixel.

    Raises:
        ParameterError: a non-positive ``round_trip_px``.

    Example:
        >>> from spherefast_warp import EquidistantModel
        >>> cam = EquidistantModel.from_fov(180.0, (64, 64), margin_px=8.0)
        >>> region = calibration_region(cam)
        >>> bool(region[32, 32]), bool(region[0, 0])
        (True, False)
    """
    if not round_trip_px > 0:
        raise ParameterError(f"round_trip_px must be > 0, got {round_trip_px}")
    grid = model.pixel_grid()
    with np.errstate(all="ignore"):
        bearings, ok = model.unproject(grid)
        back, ok_back = model.project(bearings)
        err = np.linalg.norm(back - grid, axis=1)
    ok &= ok_back & (err <= round_trip_px)
    return ok.reshape(model.size_hw)


@dataclass(frozen=True, eq=False)
class ValidRegion:
    """Where a camera sees the scene, and where detection may look.

    Attributes:
        source: ``"user"``, ``"frames"`` (fitted circle, within the calibration) or
            ``"calibration"``.
        area: ``[H, W]`` bool, pixels that see the scene.
        mask: ``[H, W]`` bool, the detection mask: ``area`` shrunk by ``shrink_px``
            (a user mask as given).
        shrink_px: how far the mask keeps from the border of ``area``, pixels: the
            ring's (largest) reach plus ``margin_px``.
        margin_px: kept beyond the ring's reach, pixels.
        outer: the fitted image circle, when the frames were used.
        inner: the fitted blind spot of a catadioptric camera, when found.
        note: why the frames' fit was not used (empty when it was, or not tried).
    """

    source: str
    area: np.ndarray
    mask: np.ndarray
    shrink_px: float
    outer: Circle | None = None
    inner: BlindSpot | None = None
    margin_px: float = 0.0
    note: str = ""

    @property
    def size_hw(self) -> tuple[int, int]:
        return (int(self.mask.shape[0]), int(self.mask.shape[1]))

    def for_ring(self, ring_radius_px: float | np.ndarray) -> ValidRegion:
        """This region with its detection mask kept ``ring_radius_px`` (a number or an
        ``[H, W]`` map, e.g. :func:`ring_reach_px` of the detector's table) plus the
        same margin from the border. A user mask is returned unchanged.

        Raises:
            ParameterError: a negative radius or a map of the wrong shape.
        """
        if self.source == "user":
            return self
        radius = _check_radius(ring_radius_px, self.size_hw)
        return replace(
            self,
            mask=shrink(self.area, radius + self.margin_px),
            shrink_px=float(radius.max()) + self.margin_px,
        )

    def border_distance(self) -> np.ndarray:
        """``[H, W]`` float32 distance of each pixel of ``area`` to the nearest pixel
        outside it (the frame's own edge does not count), 0 outside ``area``."""
        return border_distance(self.area)

    def describe(self) -> dict[str, Any]:
        """A JSON-serialisable summary (for MCAP metadata and the service's info reply)."""
        h, w = self.size_hw
        out: dict[str, Any] = {
            "source": self.source,
            "size_hw": [h, w],
            "shrink_px": round(self.shrink_px, 2),
            "area_fraction": round(float(self.area.mean()), 4),
            "mask_fraction": round(float(self.mask.mean()), 4),
            "centre_xy": None,
            "radius_px": None,
            "inner_centre_xy": None,
            "inner_radius_px": None,
        }
        if self.outer is not None:
            out.update(
                centre_xy=[round(v, 2) for v in self.outer.centre_xy],
                radius_px=round(self.outer.radius_px, 2),
                outer=self.outer.describe(),
            )
        if self.inner is not None:
            out.update(
                inner_centre_xy=[round(v, 2) for v in self.inner.centre_xy],
                inner_radius_px=round(self.inner.radius_px, 2),
                inner=self.inner.describe(),
            )
        if self.note:
            out["note"] = self.note
        return out

    def write_png(self, path: str | os.PathLike[str]) -> None:
        """Write the detection mask as an 8-bit PNG (255 = detect, 0 = not), the format
        :func:`spherefast_warp.masks.load_mask` reads back.

        Raises:
            ParameterError: the file cannot be written.
        """
        if not cv2.imwrite(os.fspath(path), np.where(self.mask, 255, 0).astype(np.uint8)):
            raise ParameterError(f"cannot write mask image {path}")


def border_distance(area: np.ndarray) -> np.ndarray:
    """``[H, W]`` float32 Euclidean distance of each pixel of ``area`` to the nearest pixel
    outside it; the frame's edge is not a border (a region of the whole frame has
    distance ``inf`` everywhere), and pixels outside ``area`` have distance 0."""
    a = np.asarray(area, dtype=bool)
    if a.all():
        return np.full(a.shape, np.inf, np.float32)
    # pad with "inside" so that the frame edge is no border
    padded = np.pad(a, 1, constant_values=True).astype(np.uint8)
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.asarray(dist[1:-1, 1:-1], dtype=np.float32)


def shrink(area: np.ndarray, shrink_px: float | np.ndarray) -> np.ndarray:
    """``[H, W]`` bool: pixels of ``area`` farther than ``shrink_px`` (a number or an
    ``[H, W]`` map, e.g. each pixel's ring reach plus a margin) from its border."""
    return border_distance(area) > np.asarray(shrink_px, dtype=np.float32)


def valid_region(
    model: CameraModel,
    frames: np.ndarray | Iterable[np.ndarray] | None = None,
    *,
    user_mask: Any = None,
    ring_radius_px: float | np.ndarray = DEFAULT_RING_RADIUS_PX,
    margin_px: float | None = None,
    round_trip_px: float = ROUND_TRIP_PX,
    calibration: np.ndarray | None = None,
    seed: int = 0,
) -> ValidRegion:
    """The valid region of ``model``'s camera, from the calibration, its frames or a mask.

    Args:
        model: the camera model.
        frames: one image or several (the camera's first frames) to fit the image circle
            and blind spot to; None: the calibration alone.
        user_mask: an ``[H, W]`` mask (non-zero = detect) that replaces everything else.
        ring_radius_px: the sampling ring's reach, pixels: a number or an ``[H, W]`` map.
        margin_px: kept beyond the ring's reach (None: half the width of the rim's
            grey-level fall-off, measured on the frames; of :data:`DEFAULT_EDGE_PX`
            without them).
        round_trip_px: see :func:`calibration_region`.
        calibration: ``calibration_region(model, round_trip_px=...)`` when already known
            (it costs a round trip of every pixel: seconds for a 1440x1440 lens).
        seed: seeds the circle fit.

    Returns:
        A :class:`ValidRegion`.

    Raises:
        ParameterError: a mask of the wrong size, a negative radius or margin.
        ImageShapeError: frames that are not images of the model's size.

    Example:
        >>> from spherefast_warp import EquidistantModel
        >>> cam = EquidistantModel.from_fov(190.0, (120, 160))
        >>> valid_region(cam).source
        'calibration'
    """
    h, w = model.size_hw
    radius = _check_radius(ring_radius_px, (h, w))
    if margin_px is not None and not margin_px >= 0:
        raise ParameterError(f"margin_px must be >= 0, got {margin_px}")
    if user_mask is not None:
        mask = check_mask(user_mask, (h, w), name="user mask")
        return ValidRegion("user", mask, mask, 0.0)
    calib = (
        calibration_region(model, round_trip_px=round_trip_px)
        if calibration is None
        else check_mask(calibration, (h, w), name="calibration region")
    )
    outer = inner = None
    note = ""
    if frames is not None:
        outer, inner, note = _checked_fit(model, frames, calib, seed)
    area = calib.copy()
    edge = DEFAULT_EDGE_PX
    if outer is not None:
        area &= _disc(outer.centre_xy, outer.radius_px, (h, w))
        if np.isfinite(outer.edge_px):
            edge = outer.edge_px
        if inner is not None:
            spot = np.zeros((h, w), np.uint8)
            cv2.fillConvexPoly(spot, np.round(inner.outline_xy).astype(np.int32), 1)
            area &= ~spot.astype(bool)
    margin = 0.5 * edge if margin_px is None else float(margin_px)
    source = "frames" if outer is not None else "calibration"
    mask = shrink(area, radius + margin)
    shrink_px = float(radius.max()) + margin
    return ValidRegion(source, area, mask, shrink_px, outer, inner, margin, note)


def _check_radius(ring_radius_px: Any, size_hw: tuple[int, int]) -> np.ndarray:
    radius = np.asarray(ring_radius_px, dtype=np.float64)
    if radius.shape not in ((), tuple(size_hw)) or not np.all(radius >= 0):
        raise ParameterError(
            f"ring_radius_px must be a number >= 0 or an [{size_hw[0]}, {size_hw[1]}] map of "
            f"them, got {radius.shape and f'shape {radius.shape}' or radius}"
        )
    return radius


def ring_reach_px(lut: RingLUT, near: np.ndarray | None = None) -> np.ndarray:
    """``[H, W]`` float32: how far the farthest ring sample of each pixel's ring in
    ``lut`` lies from it, pixels; over the tested pixels of ``near`` (``[H, W]`` bool,
    e.g. a band along a border: only there does the reach matter), 0 elsewhere.

    Example:
        >>> from spherefast_warp import EquidistantModel, build_lut
        >>> lut = build_lut(EquidistantModel.from_fov(190.0, (64, 64)), ring="planar")
        >>> round(float(ring_reach_px(lut).max()), 2)
        3.16
    """
    h, w = lut.size_hw
    sel = lut.mask.astype(bool) if near is None else lut.mask.astype(bool) & near
    idx = np.flatnonzero(sel.ravel())
    out = np.zeros(h * w, np.float32)
    for start in range(0, idx.size, 1 << 16):
        part = idx[start : start + (1 << 16)]
        if lut.layout == "uniform":
            q = unpack_offsets(lut.packed[0])[None].astype(np.int64)
        elif lut.layout == "exact":
            q = unpack_offsets(lut.packed[part]).astype(np.int64)
        elif lut.layout == "affine":
            q = affine_offsets(lut.packed[part])
        else:  # radial: the per-pixel affine words the kernel derives from the table
            assert lut.radial is not None
            xy = np.stack([part % w, part // w], axis=1).astype(np.float64)
            params, _ = lut.radial.expand(xy)
            q = affine_offsets(pack_affine(params))
        out[part] = np.linalg.norm(q / FIXED_ONE, axis=2).max(axis=1)
    return out.reshape(h, w)


def _disc(centre: tuple[float, float], radius: float, size_hw: tuple[int, int]) -> np.ndarray:
    yy, xx = np.mgrid[0 : size_hw[0], 0 : size_hw[1]]
    return np.hypot(xx - centre[0], yy - centre[1]) <= radius


def _radius_at_incidence(model: CameraModel, theta: float) -> float:
    """Smallest image distance from the principal point at which rays reach ``theta``."""
    phi = np.linspace(0.0, 2 * math.pi, 72, endpoint=False)
    b = np.stack(
        [
            math.sin(theta) * np.cos(phi),
            math.sin(theta) * np.sin(phi),
            np.full(phi.shape, math.cos(theta)),
        ],
        axis=1,
    )
    xy, ok = model.project(b)
    if not ok.any():
        return 0.0
    cx, cy = model.principal_point_xy
    return float(np.hypot(xy[ok, 0] - cx, xy[ok, 1] - cy).min())


def _checked_fit(
    model: CameraModel, frames: Any, calib: np.ndarray, seed: int
) -> tuple[Circle | None, BlindSpot | None, str]:
    """The frames' circle and blind spot if they agree with the calibration; else the
    reason they were dropped."""
    h, w = model.size_hw
    cx, cy = model.principal_point_xy
    r_min = _radius_at_incidence(model, MIN_RIM_INCIDENCE * model.max_incidence)
    fit = fit_image_circle(
        [frames] if isinstance(frames, np.ndarray) else frames,
        centre_xy=(cx, cy),
        radius_range_px=(r_min, math.hypot(h, w)),
        size_hw=(h, w),
        seed=seed,
    )
    c = fit.outer
    if c is None:
        return None, None, f"frames: {fit.reason}; using the calibration alone"
    off = math.hypot(c.centre_xy[0] - cx, c.centre_xy[1] - cy)
    tol = CENTRE_TOLERANCE * c.radius_px + CENTRE_TOLERANCE_PX
    if off > tol:
        return (
            None,
            None,
            (
                f"frames: the image circle's centre ({c.centre_xy[0]:.1f}, {c.centre_xy[1]:.1f}) "
                f"lies {off:.1f} px from the calibration's principal point ({cx:.1f}, {cy:.1f}), "
                f"more than {tol:.1f} px: the calibration may be another camera's; using the "
                "calibration alone"
            ),
        )
    # the circle's in-frame arc must lie inside the calibrated region (3 px of slack)
    ang = np.linspace(0.0, 2 * math.pi, 720, endpoint=False)
    px = np.round(c.centre_xy[0] + c.radius_px * np.cos(ang)).astype(int)
    py = np.round(c.centre_xy[1] + c.radius_px * np.sin(ang)).astype(int)
    seen = (px >= 0) & (px < w) & (py >= 0) & (py < h)
    grown = cv2.dilate(calib.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    outside = float((~grown[py[seen], px[seen]]).mean()) if seen.any() else 0.0
    if outside > MAX_ARC_OUTSIDE:
        return (
            None,
            None,
            (
                f"frames: {outside:.0%} of the image circle (r {c.radius_px:.1f} px) lies "
                "outside the calibrated field of view: the calibration may be another "
                "camera's; using the calibration alone"
            ),
        )
    return c, fit.inner, ""
