"""The image circle of a fisheye and the annulus of a catadioptric camera, fitted to frames.

A circular fisheye projects the scene into a disc and leaves the rest of the sensor black;
a catadioptric camera also sees itself in the mirror, a dark disc at the centre. Neither
border is in the calibration file, and where the scene meets it the segment test fires
on corners that are not in the world. This module finds both borders in the frames:

1. The frames are reduced to their per-pixel maximum: the scene moves, the border does
   not, so dark scene parts of one frame are lit in another.
2. Profiles of that image are sampled along rays from a centre hint (the calibration's
   principal point). On each ray the candidate rim points are the local maxima of the
   drop ``p(r - d) - p(r + d)`` (``d`` = :data:`STEP_HALF_PX`) whose outer side is much
   darker than its inner side; for the blind spot, the rises.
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

The check against the calibration (centre near the principal point, radius inside the
calibrated field of view) is the caller's: :mod:`spherefast_warp.valid_region`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .errors import ImageShapeError, ParameterError
from .images import to_gray_u8

#: Half-width of the step a rim point is tested with: ``p(r - d) - p(r + d)``, pixels.
STEP_HALF_PX = 2.0
#: Profile sampling step along a ray, pixels.
PROFILE_STEP_PX = 0.5
#: Distance of an edge point from a circle for it to count as on it, pixels.
INLIER_PX = 2.0
#: Candidate rim points kept per ray (the strongest drops).
CANDIDATES_PER_RAY = 4
#: Fraction of a circle's in-frame arc that must carry edge points.
MIN_COVERAGE = 0.5
#: Fraction of a blind spot's in-frame arc that must carry edge points.
MIN_COVERAGE_INNER = 0.7
#: Smallest fraction of a circle's circumference inside the frame (about 36 degrees).
MIN_VISIBLE = 0.1
#: The dark side of a border: at most this fraction of the bright side's grey level.
DARK_RATIO = 0.5
#: RANSAC hypotheses (triples of candidates).
RANSAC_ITERATIONS = 1500
#: A blind spot lies inside this fraction of the outer circle's radius.
INNER_MAX_FRACTION = 0.75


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
    """

    centre_xy: tuple[float, float]
    radius_px: float
    coverage: float
    visible: float
    rms_px: float
    edge_px: float
    contrast: float

    def describe(self) -> dict[str, Any]:
        return {
            "centre_xy": [round(self.centre_xy[0], 2), round(self.centre_xy[1], 2)],
            "radius_px": round(self.radius_px, 2),
            "coverage": round(self.coverage, 3),
            "visible": round(self.visible, 3),
            "rms_px": round(self.rms_px, 3),
            "edge_px": round(self.edge_px, 2),
            "contrast": round(self.contrast, 1),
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
    inner: Circle | None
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
    frames: Iterable[Any] | np.ndarray,
    *,
    centre_xy: tuple[float, float] | None = None,
    max_centre_offset_px: float | None = None,
    seed: int = 0,
) -> CircleFit:
    """Fit the image circle (and a catadioptric blind spot) to one or more frames.

    Args:
        frames: one ``[H, W]`` image (gray, BGR, BGRA) or an iterable of them (the first
            frames of a camera); their per-pixel maximum is fitted.
        centre_xy: where rays start, e.g. the calibration's principal point (None: the
            image centre).
        max_centre_offset_px: circles whose centre lies farther than this from
            ``centre_xy`` are not considered (None: a quarter of the shorter image side).
        seed: seeds the RANSAC sampling (the fit is deterministic for a given seed).

    Returns:
        A :class:`CircleFit`.

    Raises:
        ImageShapeError: no frames, or frames that are not images of one size.
        ParameterError: a non-finite centre or a negative offset.

    Example:
        >>> yy, xx = np.mgrid[0:120, 0:160]
        >>> disc = np.where(np.hypot(xx - 80, yy - 60) <= 50, 180, 0).astype(np.uint8)
        >>> fit = fit_image_circle(disc)
        >>> round(fit.outer.radius_px), fit.inner is None
        (50, True)
    """
    img = frames if isinstance(frames, np.ndarray) and frames.ndim == 2 else None
    if img is None and isinstance(frames, np.ndarray) and frames.ndim == 3:
        img = to_gray_u8(frames)
    img = brightest([img] if img is not None else frames)
    h, w = img.shape
    cx, cy = ((w - 1) / 2.0, (h - 1) / 2.0) if centre_xy is None else centre_xy
    if not (math.isfinite(cx) and math.isfinite(cy)):
        raise ParameterError(f"centre_xy must be finite, got {centre_xy}")
    max_off = 0.25 * min(h, w) if max_centre_offset_px is None else float(max_centre_offset_px)
    if not max_off >= 0:
        raise ParameterError(f"max_centre_offset_px must be >= 0, got {max_centre_offset_px}")
    smooth = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.0)
    rays = _Rays(smooth, (float(cx), float(cy)))
    rng = np.random.default_rng(seed)
    floor = max(10.0, 0.1 * float(np.percentile(img, 99) - np.percentile(img, 1)))
    drops = rays.candidates(floor, sign=1.0)
    outer = _best_circle(rays, drops, max_off, (4.0, math.hypot(h, w)), rng)
    reason = ""
    if outer is None:
        reason = "no circle of dark-outside edge points about the centre"
    else:
        outer, reason = _accept(rays, outer, drops, MIN_COVERAGE)
    r_lim = INNER_MAX_FRACTION * (outer.radius_px if outer is not None else 0.5 * min(h, w))
    inner = None
    rises = rays.candidates(floor, sign=-1.0)
    rises = rises.select(rises.r < r_lim)
    guess = _best_circle(rays, rises, max_off, (4.0, r_lim), rng)
    if guess is not None:
        inner, _ = _accept(rays, guess, rises, MIN_COVERAGE_INNER, inside_dark=True)
    return CircleFit(outer, inner, reason)


# -- rays and edge candidates ---------------------------------------------------------------


@dataclass(frozen=True)
class _Points:
    """Edge candidates: ray index, radius along the ray, position, step strength."""

    ray: np.ndarray
    r: np.ndarray
    xy: np.ndarray
    strength: np.ndarray

    def select(self, keep: np.ndarray) -> _Points:
        return _Points(self.ray[keep], self.r[keep], self.xy[keep], self.strength[keep])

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
            out[s : s + 256] = cv2.remap(self.image, mx[s : s + 256], my[s : s + 256],
                                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
        out[(mx < 0) | (mx > w - 1) | (my < 0) | (my > h - 1)] = np.nan
        return out

    def candidates(self, floor: float, *, sign: float) -> _Points:
        """The strongest steps on each ray: drops (outward dark) for ``sign=1``, rises
        for ``sign=-1``; each at least ``floor`` grey levels, its dark side at most
        :data:`DARK_RATIO` of its bright side."""
        d = int(round(STEP_HALF_PX / PROFILE_STEP_PX))
        p = self.profile
        n_r = p.shape[1]
        step = np.full(p.shape, np.nan, np.float32)
        step[:, d : n_r - d] = sign * (p[:, : n_r - 2 * d] - p[:, 2 * d :])
        # mean grey level of [r - 3d, r - d] and [r + d, r + 3d], by cumulative sums
        csum = np.concatenate([np.zeros((p.shape[0], 1)), np.cumsum(p, axis=1)], axis=1)
        before = np.full(p.shape, np.nan)
        after = np.full(p.shape, np.nan)
        k = np.arange(3 * d, n_r - 3 * d)
        before[:, k] = (csum[:, k - d + 1] - csum[:, k - 3 * d]) / (2 * d + 1)
        after[:, k] = (csum[:, k + 3 * d + 1] - csum[:, k + d]) / (2 * d + 1)
        bright, dark = (before, after) if sign > 0 else (after, before)
        with np.errstate(invalid="ignore"):
            peak = np.zeros(p.shape, bool)
            peak[:, 1:-1] = (step[:, 1:-1] >= step[:, :-2]) & (step[:, 1:-1] > step[:, 2:])
            ok = peak & (step >= floor) & (dark <= DARK_RATIO * bright)
        score = np.where(ok, step, -np.inf)
        top = min(CANDIDATES_PER_RAY, n_r)
        idx = np.argpartition(-score, top - 1, axis=1)[:, :top]
        rows = np.repeat(np.arange(p.shape[0]), top)
        cols = idx.ravel()
        keep = np.isfinite(score[rows, cols])
        rows, cols = rows[keep], cols[keep]
        # sub-sample position: the vertex of the parabola through the step's peak
        c0, c1, c2 = step[rows, cols - 1], step[rows, cols], step[rows, cols + 1]
        den = c0 - 2 * c1 + c2
        with np.errstate(invalid="ignore", divide="ignore"):
            off = np.where(np.abs(den) > 1e-6, 0.5 * (c0 - c2) / den, 0.0)
        r = (cols + np.clip(np.nan_to_num(off), -0.5, 0.5)) * PROFILE_STEP_PX
        ang = self.angle[rows]
        xy = np.stack([self.centre[0] + r * np.cos(ang), self.centre[1] + r * np.sin(ang)], 1)
        return _Points(rows, r, xy, c1.astype(np.float64))


# -- fitting --------------------------------------------------------------------------------


def _circles_through(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``[K, 2]`` and radii ``[K]`` of circles through point triples ``[K, 3, 2]``."""
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    d = 2 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1])
             + c[:, 0] * (a[:, 1] - b[:, 1]))  # fmt: skip
    sa, sb, sc = (np.sum(v * v, axis=1) for v in (a, b, c))
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = (sa * (b[:, 1] - c[:, 1]) + sb * (c[:, 1] - a[:, 1]) + sc * (a[:, 1] - b[:, 1])) / d
        uy = (sa * (c[:, 0] - b[:, 0]) + sb * (a[:, 0] - c[:, 0]) + sc * (b[:, 0] - a[:, 0])) / d
    centre = np.stack([ux, uy], axis=1)
    return centre, np.hypot(a[:, 0] - ux, a[:, 1] - uy)


def _scores(pts: _Points, n_rays: int, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Sum over rays of the strongest candidate within :data:`INLIER_PX` of each circle."""
    out = np.zeros(len(radii))
    for s in range(0, len(radii), 256):
        c, r = centres[s : s + 256], radii[s : s + 256]
        dist = np.abs(np.hypot(pts.xy[None, :, 0] - c[:, :1], pts.xy[None, :, 1] - c[:, 1:])
                      - r[:, None])  # fmt: skip
        weight = np.where(dist <= INLIER_PX, pts.strength[None, :], 0.0)
        best = np.zeros((len(r), n_rays))
        for j in range(len(r)):
            np.maximum.at(best[j], pts.ray, weight[j])
        out[s : s + 256] = best.sum(axis=1)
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
    hist = np.bincount(np.round(pts.r).astype(int), weights=pts.strength)
    hist = np.convolve(hist, np.ones(3), mode="same")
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
    best = int(np.argmax(_scores(pts, rays.n, centres, radii)))
    centre, radius = centres[best], float(radii[best])
    for tol in (2 * INLIER_PX, INLIER_PX, INLIER_PX):
        sel = _inliers(pts, rays.n, centre, radius, tol)
        if sel.size < 3:
            return None
        centre, radius = _refine(pts.xy[sel], centre, radius)
    if np.hypot(*(centre - hint)) > max_off or not r_range[0] <= radius <= r_range[1]:
        return None
    return centre, radius


def _inliers(pts: _Points, n_rays: int, centre: np.ndarray, radius: float, tol: float):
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
    rays: _Rays,
    fit: tuple[np.ndarray, float],
    pts: _Points,
    min_coverage: float,
    *,
    inside_dark: bool = False,
) -> tuple[Circle | None, str]:
    """The fitted circle with its measures, if it passes the acceptance tests."""
    centre, radius = fit
    h, w = rays.size_hw
    n = rays.n
    ang = rays.angle
    cx, cy = centre
    margin = 3 * STEP_HALF_PX
    px, py = cx + radius * np.cos(ang), cy + radius * np.sin(ang)
    inside = (px >= margin) & (px <= w - 1 - margin) & (py >= margin) & (py <= h - 1 - margin)
    visible = float(inside.mean())
    sel = _inliers(pts, n, centre, radius, INLIER_PX)
    # which circle angles carry an edge point (angles about the fitted centre)
    a = np.arctan2(pts.xy[sel, 1] - cy, pts.xy[sel, 0] - cx) % (2 * math.pi)
    hit = np.zeros(n, bool)
    hit[np.round(a / (2 * math.pi / n)).astype(int) % n] = True
    coverage = float((hit & inside).sum() / max(1, inside.sum()))
    res = np.hypot(*(pts.xy[sel] - centre).T) - radius
    rms = float(np.sqrt(np.mean(res * res))) if sel.size else math.inf
    # grey levels across the circle, sampled about the fitted centre on the in-frame arc
    offs = np.arange(-12.0, 12.0 + PROFILE_STEP_PX, PROFILE_STEP_PX)
    prof = rays.sample((cx, cy), ang[inside], radius + offs)
    lo, hi = (prof[:, offs > 4], prof[:, offs < -4])
    if inside_dark:
        lo, hi = hi, lo
    dark, bright = float(np.nanmedian(lo)) if lo.size else math.nan, (
        float(np.nanmedian(hi)) if hi.size else math.nan
    )
    contrast = bright - dark
    edge = _edge_width(prof if not inside_dark else prof[:, ::-1], offs)
    circle = Circle((float(cx), float(cy)), radius, coverage, visible, rms, edge, contrast)
    if visible < MIN_VISIBLE:
        return None, f"only {visible:.0%} of the fitted circle (r {radius:.1f} px) is in the frame"
    if coverage < min_coverage:
        return None, (f"edge points cover {coverage:.0%} of the fitted circle's in-frame arc "
                      f"(r {radius:.1f} px; need {min_coverage:.0%})")  # fmt: skip
    if not dark <= DARK_RATIO * bright:
        return None, (f"outside the fitted circle (r {radius:.1f} px) is not dark: grey "
                      f"{dark:.0f} against {bright:.0f} inside")  # fmt: skip
    return circle, ""


def _edge_width(prof: np.ndarray, offs: np.ndarray) -> float:
    """Median 10-90 % width of the falling steps in ``prof`` (rows: rays), pixels."""
    widths = []
    for row in prof:
        if np.isnan(row).any():
            continue
        hi, lo = float(np.median(row[offs < -4])), float(np.median(row[offs > 4]))
        if hi - lo < 1:
            continue
        frac = (row - lo) / (hi - lo)
        above90 = np.flatnonzero(frac >= 0.9)
        below10 = np.flatnonzero(frac <= 0.1)
        if above90.size and below10.size:
            widths.append(offs[below10[0]] - offs[above90[above90 < below10[0]][-1]]
                          if (above90 < below10[0]).any() else np.nan)  # fmt: skip
    widths = [v for v in widths if np.isfinite(v)]
    return float(np.median(widths)) if widths else math.nan
