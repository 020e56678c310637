"""The image circle of a fisheye and the annulus of a catadioptric camera, fitted to frames.

A circular fisheye projects the scene into a disc and leaves the rest of the sensor black;
a catadioptric camera also sees itself in the mirror, a dark disc at the centre. Neither
border is in the calibration file, and where the scene meets it the segment test fires
on corners that are not in the world. This module fits the circle to the frames (and
has :mod:`spherefast_warp.blind_spot` look for the dark centre inside it):

1. The frames are reduced to their per-pixel maximum: the scene moves, the border does
   not, so dark scene parts of one frame are lit in another.
2. Profiles of that image are sampled along rays from a centre hint (the calibration's
   principal point). On each ray the candidate rim points are the local maxima of the
   drop ``p(r - d) - p(r + d)`` (``d`` = :data:`STEP_HALF_PX`) whose outer side is much
   darker than its inner side.
3. RANSAC (Fischler & Bolles 1981) over triples of candidates, plus circles about the
   centre hint at the peaks of the candidates' radius histogram. A circle scores the
   sum, over rays, of the strongest drop within :data:`INLIER_PX` of it: the real rim is
   a strong drop on every ray where it is in the frame, while the outer edge of a dim
   halo (scattered light just outside the circle) is a weak one, and scene edges do not
   line up on a circle about the centre. The best circle is refitted by least squares
   (geometric distance, Gauss-Newton) to its inliers, one per ray.
4. A circle is accepted when edge points cover at least :data:`MIN_COVERAGE` of its
   in-frame arc (so a circle clipped by the sensor edge still counts) and the band
   outside it is at most half as bright as the band inside it.

The check against the calibration (centre near the
principal point, radius inside the calibrated field of view) is the caller's:
:mod:`spherefast_warp.valid_region`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .blind_spot import DARK_RATIO, BlindSpot, find_blind_spot
from .errors import ImageShapeError, ParameterError
from .images import to_gray_u8

#: Half-width of the step a rim point is tested with: ``p(r - d) - p(r + d)``, pixels.
STEP_HALF_PX = 4.0
#: Profile sampling step along a ray, pixels.
PROFILE_STEP_PX = 0.5
#: Distance of an edge point from a circle for it to count as on it, pixels.
INLIER_PX = 2.0
#: Candidate rim points kept per ray (the strongest drops).
CANDIDATES_PER_RAY = 4
#: Fraction of a circle's in-frame arc that must carry edge points.
MIN_COVERAGE = 0.35
#: Smallest fraction of a circle's circumference inside the frame (about 36 degrees).
MIN_VISIBLE = 0.1
#: RANSAC hypotheses (triples of candidates).
RANSAC_ITERATIONS = 1500


@dataclass(frozen=True)
class Circle:
    """A border circle fitted to frames.

    Attributes:
        centre_xy: centre (x = column, y = row), pixels.
        radius_px: radius, pixels; the grey level is halfway between the two sides there.
        coverage: fraction of the in-frame arc that carries edge points.
        visible: fraction of the circumference inside the frame.
        rms_px: root-mean-square distance of the inlier edge points from the circle.
        edge_px: median 10-90 % width of the grey-level step across the circle, pixels.
        contrast: median grey-level step across the circle (bright side - dark side).
        dark_grey: median grey level 4-12 px outside the circle (the border, or a halo).
    """

    centre_xy: tuple[float, float]
    radius_px: float
    coverage: float
    visible: float
    rms_px: float
    edge_px: float
    contrast: float
    dark_grey: float

    def describe(self) -> dict[str, Any]:
        return {
            "centre_xy": [round(self.centre_xy[0], 2), round(self.centre_xy[1], 2)],
            "radius_px": round(self.radius_px, 2),
            "coverage": round(self.coverage, 3),
            "visible": round(self.visible, 3),
            "rms_px": round(self.rms_px, 3),
            "edge_px": round(self.edge_px, 2),
            "contrast": round(self.contrast, 1),
            "dark_grey": round(self.dark_grey, 1),
        }


@dataclass(frozen=True)
class CircleFit:
    """The outcome of :func:`fit_image_circle`.

    Attributes:
        outer: the image circle (fisheye) or the mirror's rim (catadioptric); None when no
            circle passed the acceptance tests.
        inner: the central blind spot of a catadioptric camera, or None.
        reason: why ``outer`` is None (empty when it was found).
    """

    outer: Circle | None
    inner: BlindSpot | None
    reason: str = ""


def brightest(frames: Iterable[Any], size_hw: tuple[int, int] | None = None) -> np.ndarray:
    """The per-pixel maximum of ``frames`` (gray, BGR or BGRA), as ``[H, W]`` uint8.

    Raises:
        ImageShapeError: no frame, a frame that is not an image, or frames of two sizes.
    """
    out: np.ndarray | None = None
    for frame in frames:
        gray = to_gray_u8(frame, size_hw if out is None else out.shape)
        out = gray.copy() if out is None else np.maximum(out, gray, out=out)
    if out is None:
        raise ImageShapeError("no frames to fit the image circle to")
    return out


def fit_image_circle(
    frames: np.ndarray | Iterable[np.ndarray],
    *,
    centre_xy: tuple[float, float] | None = None,
    max_centre_offset_px: float | None = None,
    radius_range_px: tuple[float, float] | None = None,
    min_coverage: float = MIN_COVERAGE,
    size_hw: tuple[int, int] | None = None,
    seed: int = 0,
) -> CircleFit:
    """Fit the image circle (and a catadioptric blind spot) to one or more frames.

    Args:
        frames: one image (``[H, W]`` gray, BGR or BGRA array) or an iterable of them
            (e.g. the first frames of a camera); their per-pixel maximum is fitted.
        centre_xy: where the rays start, e.g. the calibration's principal point (None:
            the image centre).
        max_centre_offset_px: circles whose centre lies farther than this from
            ``centre_xy`` are not considered (None: a quarter of the shorter image side).
        radius_range_px: (smallest, largest) radius considered for the image circle,
            pixels (None: 4 px to the image diagonal).
        min_coverage: fraction of the circle's in-frame arc that must carry edge points.
        size_hw: the frames' (height, width), checked when given.
        seed: seeds the RANSAC sampling (the fit is deterministic for a given seed).

    Returns:
        A :class:`CircleFit`.

    Raises:
        ImageShapeError: no frames, or frames that are not images of one size.
        ParameterError: a non-finite centre, or a negative offset, radius or coverage.

    Example:
        >>> yy, xx = np.mgrid[0:120, 0:160]
        >>> disc = np.where(np.hypot(xx - 80, yy - 60) <= 50, 180, 0).astype(np.uint8)
        >>> fit = fit_image_circle(disc)
        >>> round(fit.outer.radius_px), fit.inner is None
        (50, True)
    """
    img = brightest([frames] if isinstance(frames, np.ndarray) else frames, size_hw)
    h, w = img.shape
    cx, cy = ((w - 1) / 2.0, (h - 1) / 2.0) if centre_xy is None else centre_xy
    if not (math.isfinite(cx) and math.isfinite(cy)):
        raise ParameterError(f"centre_xy must be finite, got {centre_xy}")
    max_off = 0.25 * min(h, w) if max_centre_offset_px is None else float(max_centre_offset_px)
    r_range = (4.0, math.hypot(h, w)) if radius_range_px is None else radius_range_px
    if not (max_off >= 0 and 0 <= r_range[0] <= r_range[1] and 0 <= min_coverage <= 1):
        raise ParameterError(
            f"need max_centre_offset_px >= 0, 0 <= radius_range_px[0] <= [1] and "
            f"min_coverage in [0, 1]; got {max_centre_offset_px}, {radius_range_px}, "
            f"{min_coverage}"
        )
    smooth = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.0)
    rays = _Rays(smooth, (float(cx), float(cy)))
    floor = max(10.0, 0.1 * float(np.percentile(img, 99) - np.percentile(img, 1)))
    drops = rays.candidates(floor)
    guess = _best_circle(rays, drops, max_off, r_range, np.random.default_rng(seed))
    outer, reason = None, "no circle of edge points with a dark outside about the centre"
    if guess is not None:
        outer, reason = _accept(rays, guess, drops, min_coverage)
    inner = None
    if outer is not None:
        inner = find_blind_spot(
            smooth, (float(cx), float(cy)), outer.centre_xy, outer.radius_px, outer.dark_grey
        )
    return CircleFit(outer, inner, reason)


# -- rays and edge candidates ---------------------------------------------------------------


@dataclass(frozen=True)
class _Points:
    """Edge candidates: ray index, radius along the ray, position, step strength."""

    ray: np.ndarray
    r: np.ndarray
    xy: np.ndarray
    strength: np.ndarray

    def __len__(self) -> int:
        return int(self.ray.size)


class _Rays:
    """Grey-level profiles of an image along rays from a centre (NaN outside the frame)."""

    def __init__(self, image: np.ndarray, centre: tuple[float, float]) -> None:
        h, w = image.shape
        self.image, self.centre, self.size_hw = image, centre, (h, w)
        cx, cy = centre
        far = max(math.hypot(x - cx, y - cy) for x in (0, w - 1) for y in (0, h - 1))
        self.n = int(np.clip(round(2 * math.pi * min(h, w) / 2 / 3), 180, 720))
        self.angle = np.arange(self.n) * (2 * math.pi / self.n)
        self.r = np.arange(0.0, far + PROFILE_STEP_PX, PROFILE_STEP_PX)
        self.profile = self.sample(centre, self.angle, self.r)

    def sample(self, centre: tuple[float, float], angle: np.ndarray, r: np.ndarray) -> np.ndarray:
        """``[len(angle), len(r)]`` bilinear samples; NaN outside the frame."""
        h, w = self.size_hw
        mx = (centre[0] + np.cos(angle)[:, None] * r[None, :]).astype(np.float32)
        my = (centre[1] + np.sin(angle)[:, None] * r[None, :]).astype(np.float32)
        out = np.empty(mx.shape, np.float32)
        for s in range(0, mx.shape[0], 256):  # remap's maps are limited to 32767 per side
            out[s : s + 256] = cv2.remap(
                self.image,
                mx[s : s + 256],
                my[s : s + 256],
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            )
        out[(mx < 0) | (mx > w - 1) | (my < 0) | (my > h - 1)] = np.nan
        return out

    def candidates(self, floor: float) -> _Points:
        """Edge points on each ray where the grey level drops outwards.

        A step is a local maximum of ``p(r - d) - p(r + d)`` of at least ``floor`` grey
        levels whose dark side (the mean over ``[r + d, r + 3d]``) is at most
        :data:`DARK_RATIO` of its bright side. Its strength is the larger of that step
        and the one over twice the width (a lens's rim can fall off over 30 px). Kept per
        ray: the :data:`CANDIDATES_PER_RAY` strongest and the two outermost (a fisheye's
        rim is the last drop before the dark border, however weak).
        """
        d = int(round(STEP_HALF_PX / PROFILE_STEP_PX))
        p = self.profile
        n_rays, n_r = p.shape
        step = np.full(p.shape, np.nan, np.float32)
        step[:, d : n_r - d] = p[:, : n_r - 2 * d] - p[:, 2 * d :]
        wide = np.full(p.shape, np.nan, np.float32)
        wide[:, 2 * d : n_r - 2 * d] = p[:, : n_r - 4 * d] - p[:, 4 * d :]
        # mean grey level of [r - 3d, r - d] and [r + d, r + 3d], by cumulative sums
        csum = np.concatenate([np.zeros((n_rays, 1)), np.cumsum(p, axis=1)], axis=1)
        before = np.full(p.shape, np.nan)
        after = np.full(p.shape, np.nan)
        k = np.arange(3 * d, n_r - 3 * d)
        before[:, k] = (csum[:, k - d + 1] - csum[:, k - 3 * d]) / (2 * d + 1)
        after[:, k] = (csum[:, k + 3 * d + 1] - csum[:, k + d]) / (2 * d + 1)
        bright, dark = before, after
        with np.errstate(invalid="ignore"):
            strength = np.fmax(step, wide)
            peak = np.zeros(p.shape, bool)
            peak[:, 1:-1] = (step[:, 1:-1] >= step[:, :-2]) & (step[:, 1:-1] > step[:, 2:])
            ok = peak & (strength >= floor) & (dark <= DARK_RATIO * bright)
        score = np.where(ok, strength, -np.inf)
        top = min(CANDIDATES_PER_RAY, n_r)
        strongest = np.argpartition(-score, top - 1, axis=1)[:, :top]
        # the two outermost: the last two True columns of each row of ``ok``
        last = n_r - 1 - np.argmax(ok[:, ::-1], axis=1)
        masked = ok.copy()
        masked[np.arange(n_rays), last] = False
        second = n_r - 1 - np.argmax(masked[:, ::-1], axis=1)
        idx = np.concatenate([strongest, last[:, None], second[:, None]], axis=1)
        rows = np.repeat(np.arange(n_rays), idx.shape[1])
        cols = idx.ravel()
        keep = np.isfinite(score[rows, cols])
        pairs = np.unique(np.stack([rows[keep], cols[keep]], axis=1), axis=0)
        rows, cols = pairs[:, 0], pairs[:, 1]
        strength = score[rows, cols]
        # position: the steepest point within d of the step's peak (the halfway point of
        # a blurred step; the wide step's peak is pulled by whatever lies beyond the rim),
        # then the vertex of the parabola through it
        fine = np.full(p.shape, np.nan, np.float32)
        fine[:, 2 : n_r - 2] = p[:, : n_r - 4] - p[:, 4:]
        win = np.clip(cols[:, None] + np.arange(-d, d + 1)[None, :], 1, n_r - 2)
        vals = np.nan_to_num(fine[rows[:, None], win], nan=-np.inf)
        cols = win[np.arange(len(rows)), np.argmax(vals, axis=1)]
        c0, c1, c2 = fine[rows, cols - 1], fine[rows, cols], fine[rows, cols + 1]
        den = c0 - 2 * c1 + c2
        with np.errstate(invalid="ignore", divide="ignore"):
            off = np.where(np.abs(den) > 1e-6, 0.5 * (c0 - c2) / den, 0.0)
        r = (cols + np.clip(np.nan_to_num(off), -0.5, 0.5)) * PROFILE_STEP_PX
        ang = self.angle[rows]
        xy = np.stack([self.centre[0] + r * np.cos(ang), self.centre[1] + r * np.sin(ang)], 1)
        return _Points(rows, r, xy, strength.astype(np.float64))


# -- fitting --------------------------------------------------------------------------------


def _circles_through(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``[K, 2]`` and radii ``[K]`` of circles through point triples ``[K, 3, 2]``."""
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    d = 2 * (
        a[:, 0] * (b[:, 1] - c[:, 1])
        + b[:, 0] * (c[:, 1] - a[:, 1])
        + c[:, 0] * (a[:, 1] - b[:, 1])
    )
    sa, sb, sc = (np.sum(v * v, axis=1) for v in (a, b, c))
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = (sa * (b[:, 1] - c[:, 1]) + sb * (c[:, 1] - a[:, 1]) + sc * (a[:, 1] - b[:, 1])) / d
        uy = (sa * (c[:, 0] - b[:, 0]) + sb * (a[:, 0] - c[:, 0]) + sc * (b[:, 0] - a[:, 0])) / d
    centre = np.stack([ux, uy], axis=1)
    return centre, np.hypot(a[:, 0] - ux, a[:, 1] - uy)


def _scores(pts: _Points, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Sum over rays of the strongest candidate within :data:`INLIER_PX` of each circle.

    ``pts`` must be sorted by ray (as :meth:`_Rays.candidates` returns them).
    """
    starts = np.flatnonzero(np.r_[True, pts.ray[1:] != pts.ray[:-1]])
    out = np.zeros(len(radii))
    for s in range(0, len(radii), 256):
        c, r = centres[s : s + 256], radii[s : s + 256]
        dist = np.abs(
            np.hypot(pts.xy[None, :, 0] - c[:, :1], pts.xy[None, :, 1] - c[:, 1:]) - r[:, None]
        )
        weight = np.where(dist <= INLIER_PX, pts.strength[None, :], 0.0)
        out[s : s + 256] = np.maximum.reduceat(weight, starts, axis=1).sum(axis=1)
    return out


def _best_circle(
    rays: _Rays,
    pts: _Points,
    max_off: float,
    r_range: tuple[float, float],
    rng: np.random.Generator,
) -> tuple[np.ndarray, float] | None:
    """The best-scoring circle (centre, radius) refitted to its inliers, or None."""
    if len(pts) < 3:
        return None
    hint = np.asarray(rays.centre)
    # concentric seeds: the peaks of the strength-weighted radius histogram
    hist = np.convolve(
        np.bincount(np.round(pts.r).astype(int), weights=pts.strength), np.ones(3), mode="same"
    )
    seeds_r = np.argsort(-hist)[:8].astype(np.float64)
    prob = pts.strength / pts.strength.sum()
    triples = rng.choice(len(pts), size=(RANSAC_ITERATIONS, 3), p=prob)
    centres, radii = _circles_through(pts.xy[triples])
    centres = np.concatenate([centres, np.repeat(hint[None], len(seeds_r), 0)])
    radii = np.concatenate([radii, seeds_r])
    ok = np.isfinite(radii) & (radii >= r_range[0]) & (radii <= r_range[1])
    ok &= np.hypot(*(centres - hint).T) <= max_off
    if not ok.any():
        return None
    centres, radii = centres[ok], radii[ok]
    best = int(np.argmax(_scores(pts, centres, radii)))
    centre, radius = centres[best], float(radii[best])
    for tol in (2 * INLIER_PX, INLIER_PX, INLIER_PX):
        sel = _inliers(pts, centre, radius, tol)
        if sel.size < 3:
            return None
        centre, radius = _refine(pts.xy[sel], centre, radius)
    if np.hypot(*(centre - hint)) > max_off or not r_range[0] <= radius <= r_range[1]:
        return None
    return centre, radius


def _inliers(pts: _Points, centre: np.ndarray, radius: float, tol: float) -> np.ndarray:
    """Indices of the candidates within ``tol`` of the circle, the strongest per ray."""
    dist = np.abs(np.hypot(*(pts.xy - centre).T) - radius)
    near = np.flatnonzero(dist <= tol)
    if near.size == 0:
        return near
    order = near[np.lexsort((-pts.strength[near], pts.ray[near]))]
    first = np.ones(order.size, bool)
    first[1:] = pts.ray[order[1:]] != pts.ray[order[:-1]]
    return order[first]


def _refine(xy: np.ndarray, centre: np.ndarray, radius: float) -> tuple[np.ndarray, float]:
    """Geometric least-squares circle (Gauss-Newton on centre and radius)."""
    p = np.array([centre[0], centre[1], radius], dtype=np.float64)
    for _ in range(10):
        dx, dy = xy[:, 0] - p[0], xy[:, 1] - p[1]
        dist = np.hypot(dx, dy)
        dist = np.where(dist > 1e-9, dist, 1e-9)
        jac = np.stack([-dx / dist, -dy / dist, -np.ones_like(dist)], axis=1)
        step, *_ = np.linalg.lstsq(jac, -(dist - p[2]), rcond=None)
        p += step
        if np.abs(step).max() < 1e-4:
            break
    return p[:2], float(p[2])


def _accept(
    rays: _Rays, fit: tuple[np.ndarray, float], pts: _Points, min_coverage: float
) -> tuple[Circle | None, str]:
    """The fitted circle with its measures if it passes the acceptance tests, else the
    reason it failed."""
    centre, radius = fit
    h, w = rays.size_hw
    n, ang = rays.n, rays.angle
    cx, cy = float(centre[0]), float(centre[1])
    margin = 3 * STEP_HALF_PX
    px, py = cx + radius * np.cos(ang), cy + radius * np.sin(ang)
    inside = (px >= margin) & (px <= w - 1 - margin) & (py >= margin) & (py <= h - 1 - margin)
    visible = float(inside.mean())
    sel = _inliers(pts, centre, radius, INLIER_PX)
    # which angles about the fitted centre carry an edge point
    a = np.arctan2(pts.xy[sel, 1] - cy, pts.xy[sel, 0] - cx) % (2 * math.pi)
    hit = np.zeros(n, bool)
    hit[np.round(a / (2 * math.pi / n)).astype(int) % n] = True
    coverage = float((hit & inside).sum() / max(1, inside.sum()))
    res = np.hypot(*(pts.xy[sel] - centre).T) - radius
    rms = float(np.sqrt(np.mean(res * res))) if sel.size else math.inf
    # grey levels across the circle on its in-frame arc: 4..12 px inside and outside
    offs = np.arange(-12.0, 12.0 + PROFILE_STEP_PX, PROFILE_STEP_PX)
    prof = rays.sample((cx, cy), ang[inside], radius + offs)
    bright = float(np.nanmedian(prof[:, offs < -4])) if inside.any() else math.nan
    dark = float(np.nanmedian(prof[:, offs > 4])) if inside.any() else math.nan
    circle = Circle(
        (cx, cy),
        float(radius),
        coverage,
        visible,
        rms,
        _edge_width(prof, offs),
        bright - dark,
        dark,
    )
    where = f"the fitted circle (centre ({cx:.1f}, {cy:.1f}), r {radius:.1f} px)"
    if visible < MIN_VISIBLE:
        return None, f"only {visible:.0%} of {where} is in the frame"
    if coverage < min_coverage:
        return None, (
            f"edge points cover {coverage:.0%} of the in-frame arc of {where}; "
            f"{min_coverage:.0%} needed"
        )
    if not dark <= DARK_RATIO * bright:
        return None, f"outside {where} is not dark: grey {dark:.0f} against {bright:.0f} inside"
    return circle, ""


def _edge_width(prof: np.ndarray, offs: np.ndarray) -> float:
    """Median 10-90 % width of the falling steps in ``prof`` (rows: rays), pixels."""
    widths = []
    for row in prof[~np.isnan(prof).any(axis=1)]:
        hi, lo = float(np.median(row[offs < -4])), float(np.median(row[offs > 4]))
        if hi - lo < 1:
            continue
        frac = (row - lo) / (hi - lo)
        below = np.flatnonzero(frac <= 0.1)
        above = np.flatnonzero(frac[: below[0]] >= 0.9) if below.size else below
        if above.size:
            widths.append(offs[below[0]] - offs[above[-1]])
    return float(np.median(widths)) if widths else math.nan
