"""The blind spot of a catadioptric camera: the camera and its mount seen in the mirror.

At the centre of a catadioptric image the mirror shows the camera itself: a dark region
whose border is where the segment test fires on corners that are not in the world. It is
no circle in general (the mount casts its own shadow), so it is kept as a convex hull.
:func:`find_blind_spot` looks for it inside the mirror's rim that
:func:`spherefast_warp.image_circle.fit_image_circle` found, on the per-pixel maximum of
the first frames (scene parts move, the blind spot does not).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

#: A blind spot lies inside this fraction of the outer circle's radius.
INNER_MAX_FRACTION = 0.75
#: A blind spot fills at least this fraction of its convex hull.
MIN_SOLIDITY = 0.8
#: A blind spot's mean radius is at least this fraction of the outer radius: the camera
#: and its mount seen in the mirror fill a good part of it (KaidanOmni: 0.28); a smaller
#: black centre is a scene object.
MIN_INNER_FRACTION = 0.15
#: A blind spot's centroid lies this fraction of the outer radius or less from the outer
#: circle's centre (KaidanOmni: 0.05; its mount's shadow pulls the centroid aside).
MAX_INNER_OFFSET = 0.1
#: A blind spot is compact: the circle about its centroid that encloses it is at most
#: this many times the radius of the disc of its area (a disc: 1; KaidanOmni with its
#: mount's shadow: 1.1-1.35).
MAX_INNER_ELONGATION = 1.4
#: The dark side of a border (this blind spot's, or an image circle's) is at most this
#: fraction of the bright side's grey level.
DARK_RATIO = 0.5


@dataclass(frozen=True, eq=False)
class BlindSpot:
    """The dark centre of a catadioptric image (the camera seen in its mirror, its mount).

    Not a circle in general (the mount casts its own shadow), so it is kept as the convex
    hull of the dark region about the centre.

    Attributes:
        centre_xy: the region's centroid (x = column, y = row), pixels.
        radius_px: radius of the circle about ``centre_xy`` that encloses the hull, pixels.
        mean_radius_px: radius of the disc of the region's area, pixels.
        outline_xy: ``[K, 2]`` float64 vertices of the convex hull, pixels.
        contrast: median grey level of the band around the hull minus that inside it.
    """

    centre_xy: tuple[float, float]
    radius_px: float
    mean_radius_px: float
    outline_xy: np.ndarray
    contrast: float

    def describe(self) -> dict[str, Any]:
        return {
            "centre_xy": [round(self.centre_xy[0], 2), round(self.centre_xy[1], 2)],
            "radius_px": round(self.radius_px, 2),
            "mean_radius_px": round(self.mean_radius_px, 2),
            "contrast": round(self.contrast, 1),
        }


def find_blind_spot(
    image: np.ndarray,
    hint_xy: tuple[float, float],
    centre_xy: tuple[float, float],
    radius_px: float,
    border_grey: float,
) -> BlindSpot | None:
    """The dark region about the centre of a catadioptric image, or None.

    The pixels within :data:`INNER_MAX_FRACTION` of the outer radius are split twice by
    Otsu's threshold (the second time within the darker class: scene, shadows, then the
    blind spot), at most at the border's own darkness. The dark region at the centre,
    with narrow appendages opened away, is a blind spot when it:

    * does not reach that limit (a dark scene region usually does);
    * fills :data:`MIN_SOLIDITY` of its convex hull, is compact
      (:data:`MAX_INNER_ELONGATION`) and has a mean radius of at least
      :data:`MIN_INNER_FRACTION` of the outer one;
    * lies :data:`MAX_INNER_OFFSET` of the outer radius or less from the outer centre;
    * is at most :data:`DARK_RATIO` as bright as the band around it, and as dark as the
      border outside the outer circle (a black object in the scene rarely is).

    Its outline is then taken at the grey level halfway between inside and band. In one
    frame, dark scene parts that touch the blind spot make it ambiguous (None); over a
    few frames they move away.

    Args:
        image: ``[H, W]`` float grey levels (the frames' per-pixel maximum, smoothed).
        hint_xy: a pixel inside the blind spot, e.g. the principal point.
        centre_xy, radius_px: the outer circle (the mirror's rim), pixels.
        border_grey: grey level of the border just outside the outer circle.
    """
    h, w = image.shape
    r_lim = INNER_MAX_FRACTION * radius_px
    yy, xx = np.mgrid[0:h, 0:w]
    disc = np.hypot(xx - centre_xy[0], yy - centre_xy[1]) <= r_lim
    grey = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    t = 255.0
    for _ in range(2):
        vals = grey[disc & (grey <= t)]
        if vals.size < 100:
            return None
        t, _ = cv2.threshold(vals.reshape(-1, 1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    # no brighter than the border outside the outer circle: dark scene parts next to the
    # blind spot (often as dark as Otsu's second level) stay out
    t = min(t, _as_dark_as(border_grey))
    rim = disc & ~cv2.erode(disc.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    col, row = int(round(hint_xy[0])), int(round(hint_xy[1]))
    if not (0 <= col < w and 0 <= row < h):
        return None

    def region_at(level: float) -> np.ndarray | None:
        """The dark region at the centre below ``level``; None if it reaches the limit
        (a dark scene region, not a closed blind spot)."""
        _, labels = cv2.connectedComponents(((grey <= level) & disc).astype(np.uint8), None, 8)
        blob = labels == labels[row, col]
        return None if labels[row, col] == 0 or (blob & rim).any() else blob

    blob = region_at(t)
    if blob is None:
        return None
    # dark scene parts that touch the blind spot hang off it by narrow necks: an opening
    # by a tenth of its radius cuts them, the component at the centre stays
    k = 2 * max(2, int(0.1 * math.sqrt(blob.sum() / math.pi))) + 1
    opened = cv2.morphologyEx(
        blob.astype(np.uint8), cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    )
    _, parts = cv2.connectedComponents(opened, None, 8)
    if parts[row, col] == 0:
        return None
    blob = parts == parts[row, col]
    hull, filled = _hull(blob)
    band = cv2.dilate(filled, np.ones((21, 21), np.uint8)).astype(bool) & ~filled.astype(bool)
    inside_grey = float(np.median(image[blob]))
    band_grey = float(np.median(image[band])) if band.any() else math.nan
    as_dark = inside_grey <= _as_dark_as(border_grey)
    area = int(blob.sum())
    if (
        math.sqrt(area / math.pi) < MIN_INNER_FRACTION * radius_px
        or area < MIN_SOLIDITY * int(filled.sum())
        or not inside_grey <= DARK_RATIO * band_grey
        or not as_dark
    ):
        return None
    # the dark level lies low on the step: take the region at the halfway level, where
    # it only moves the outline (by up to 3 px), not where it joins dark scene parts
    half = region_at(0.5 * (inside_grey + band_grey))
    near = cv2.dilate(filled, np.ones((7, 7), np.uint8)).astype(bool)
    if half is not None and (half & ~near).sum() <= 0.01 * area:
        blob = half & near
        hull, _ = _hull(blob)
    ys, xs = np.nonzero(blob)
    c = (float(xs.mean()), float(ys.mean()))
    if math.hypot(c[0] - centre_xy[0], c[1] - centre_xy[1]) > MAX_INNER_OFFSET * radius_px:
        return None  # the camera sees itself at the mirror's centre
    outline = hull.reshape(-1, 2).astype(np.float64)
    radius = float(np.hypot(*(outline - c).T).max())
    mean_r = math.sqrt(blob.sum() / math.pi)
    if radius > MAX_INNER_ELONGATION * mean_r:
        return None  # dark scene parts joined to it: ambiguous in these frames
    return BlindSpot(c, radius, mean_r, outline, band_grey - inside_grey)


def _as_dark_as(border_grey: float) -> float:
    """The brightest grey level still counted as dark as a border of ``border_grey``."""
    return max(2.0 * border_grey, border_grey + 12.0)


def _hull(blob: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The convex hull of a region (OpenCV points) and its filled ``[H, W]`` uint8 mask."""
    hull = cv2.convexHull(cv2.findNonZero(blob.astype(np.uint8)))
    filled = np.zeros(blob.shape, np.uint8)
    cv2.fillConvexPoly(filled, hull, 1)
    return hull, filled
