"""Detector metrics: recall, localisation error, precision and repeatability by incidence.

Detections are plain arrays (``xy [M, 2]`` pixels, ``bearings [M, 3]`` unit vectors in the
camera frame, ``scores [M]``), so OpenCV's FAST and ours are scored by the same code.
Every metric is reported per incidence band (:data:`BANDS`, the angle between a ray and
the optical axis) and over all bands (key ``"all"``); an empty denominator gives NaN.

Matching is one-to-one and greedy: all candidate pairs within tolerance are sorted by
distance (ties by index) and accepted when neither side is taken yet. Each accepted pair
is then the nearest available for both of its members. (Optimal assignment would need
SciPy, which is not a dependency; for tolerances smaller than half the corner spacing the
two agree.)

Repeatability follows Mikolajczyk et al., "A comparison of affine region detectors"
(IJCV 2005), on the sphere: view-1 bearings are mapped into view 2 by the known motion
and matched within an angular tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera.base import CameraModel
from ..errors import ParameterError

#: Incidence bands (name, low, high) in degrees; a value belongs to [low, high).
BANDS: tuple[tuple[str, float, float], ...] = (
    ("0-30", 0.0, 30.0),
    ("30-60", 30.0, 60.0),
    ("60-90", 60.0, 90.0),
    (">90", 90.0, np.inf),
)


@dataclass(frozen=True)
class DetectionScores:
    """Scores of one detection set against ground truth, in one incidence band.

    Attributes:
        n_true: ground-truth corners (band by their incidence).
        n_detections: detections counted for precision (inside the region, not at a
            don't-care point; band by the detection's incidence).
        n_matched: true corners matched within ``tol_px``.
        recall: ``n_matched / n_true``.
        recall_ring: recall with the per-corner tolerances (NaN when none were given).
        precision: matched detections / ``n_detections``.
        error_mean_px: mean pixel distance of the matched pairs.
        error_median_px: median pixel distance of the matched pairs.
    """

    n_true: int
    n_detections: int
    n_matched: int
    recall: float
    recall_ring: float
    precision: float
    error_mean_px: float
    error_median_px: float


@dataclass(frozen=True)
class RepeatabilityScores:
    """Repeatability in one incidence band (of view 1).

    Attributes:
        n1: view-1 detections inside the common region.
        n2: view-2 detections inside the common region.
        n_matched: one-to-one angular matches.
        repeatability: ``n_matched / min(n1, n2)``.
    """

    n1: int
    n2: int
    n_matched: int
    repeatability: float


def band_index(incidence_rad: np.ndarray) -> np.ndarray:
    """Index into :data:`BANDS` of each incidence (radians); -1 for NaN or negative.

    Example:
        >>> band_index(np.deg2rad([0.0, 30.0, 95.0])).tolist()
        [0, 1, 3]
    """
    # 1e-12 rad of slack so that e.g. np.deg2rad(30.0) lands in the band starting at 30.
    rad = np.asarray(incidence_rad, dtype=np.float64) + 1e-12
    out = np.full(rad.shape, -1, dtype=np.int64)
    for i, (_, lo, hi) in enumerate(BANDS):
        out[(rad >= np.deg2rad(lo)) & (rad < np.deg2rad(hi))] = i
    return out


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den > 0 else float("nan")


def greedy_match(
    a: np.ndarray, b: np.ndarray, tol: float | np.ndarray, *, angular: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-to-one greedy matching of point sets by increasing distance.

    Args:
        a: ``[M, 2]`` pixels, or ``[M, 3]`` unit bearings when ``angular``.
        b: ``[N, 2]`` or ``[N, 3]`` likewise.
        tol: largest distance of a pair (pixels, or radians when ``angular``); a scalar
            or a per-``b`` array ``[N]``.
        angular: compare bearings by their angle on the unit sphere.

    Returns:
        ``(ia [K], ib [K], dist [K])``: matched indices and distances, sorted by distance.

    Example:
        >>> ia, ib, d = greedy_match(np.array([[0.0, 0], [1, 0]]), np.array([[0.9, 0]]), 3.0)
        >>> ia.tolist(), ib.tolist()
        ([1], [0])
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    tol_b = np.broadcast_to(np.asarray(tol, dtype=np.float64), (b.shape[0],))
    cand_a, cand_b, cand_d = [], [], []
    block = max(1, (1 << 22) // max(1, b.shape[0]))
    for s in range(0, a.shape[0], block):
        diff = a[s : s + block, None, :] - b[None, :, :]
        dist = np.sqrt(np.sum(diff * diff, axis=2))
        if angular:
            dist = 2.0 * np.arcsin(np.clip(dist / 2.0, 0.0, 1.0))
        ia, ib = np.nonzero(dist <= tol_b[None, :])
        cand_a.append(ia + s)
        cand_b.append(ib)
        cand_d.append(dist[ia, ib])
    if not cand_a:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0)
    ca, cb, cd = (np.concatenate(x) for x in (cand_a, cand_b, cand_d))
    order = np.lexsort((cb, ca, cd))
    used_a = np.zeros(a.shape[0], dtype=bool)
    used_b = np.zeros(b.shape[0], dtype=bool)
    keep = []
    for k in order:
        i, j = ca[k], cb[k]
        if not (used_a[i] or used_b[j]):
            used_a[i] = used_b[j] = True
            keep.append(k)
    sel = np.asarray(keep, dtype=np.int64)
    return ca[sel], cb[sel], cd[sel]


def top_k(xy: np.ndarray, scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` best-scoring detections (equal keypoint budget).

    Ties break by row, then column, so the choice is deterministic.

    Raises:
        ParameterError: negative ``k`` or mismatched lengths.

    Example:
        >>> top_k(np.array([[0.0, 0], [1, 0], [2, 0]]), np.array([1.0, 3.0, 2.0]), 2).tolist()
        [1, 2]
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if k < 0:
        raise ParameterError(f"k must be >= 0, got {k}")
    if xy.shape[0] != scores.shape[0]:
        raise ParameterError(f"{xy.shape[0]} positions but {scores.shape[0]} scores")
    order = np.lexsort((xy[:, 0], xy[:, 1], -scores))
    return order[:k]


def mask_at(mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``[N]`` bool: ``mask`` at each position rounded to a pixel (False outside)."""
    h, w = mask.shape
    col, row = np.round(xy[:, 0]), np.round(xy[:, 1])
    inside = np.isfinite(col) & np.isfinite(row) & (col >= 0) & (col < w) & (row >= 0)
    inside &= row < h
    out = np.zeros(xy.shape[0], dtype=bool)
    out[inside] = mask[row[inside].astype(int), col[inside].astype(int)]
    return out


def near_border(xy: np.ndarray, distance: np.ndarray, within_px: float) -> np.ndarray:
    """``[N]`` bool: positions within ``within_px`` of the valid region's border, or outside
    the region (``distance``: the ``[H, W]`` distance map of
    :func:`spherefast_warp.valid_region.border_distance`, 0 outside the region).

    Example:
        >>> dist = np.array([[0.0, 1.0, 2.0, 3.0]])
        >>> near_border(np.array([[0.0, 0], [1, 0], [3, 0]]), dist, 1.0).tolist()
        [True, True, False]
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    h, w = distance.shape
    col = np.clip(np.round(xy[:, 0]), 0, w - 1).astype(int)
    row = np.clip(np.round(xy[:, 1]), 0, h - 1).astype(int)
    return distance[row, col] <= within_px


def _incidence(bearings: np.ndarray) -> np.ndarray:
    b = np.asarray(bearings, dtype=np.float64).reshape(-1, 3)
    with np.errstate(invalid="ignore", divide="ignore"):  # a zero vector gives NaN
        return np.arccos(np.clip(b[:, 2] / np.linalg.norm(b, axis=1), -1.0, 1.0))


def score_detections(
    det_xy: np.ndarray,
    det_bearings: np.ndarray,
    gt_xy: np.ndarray,
    gt_incidence: np.ndarray,
    *,
    tol_px: float = 3.0,
    ring_tol_px: np.ndarray | None = None,
    region_mask: np.ndarray | None = None,
    dont_care_xy: np.ndarray | None = None,
) -> dict[str, DetectionScores]:
    """Recall, localisation error and precision of detections, per incidence band.

    * recall = true corners matched one-to-one within ``tol_px`` / true corners
      (banded by the true corner's incidence); ``recall_ring`` uses ``ring_tol_px``;
    * localisation error = pixel distance of those matches;
    * precision = matched detections / detections counted, where a detection counts if
      it lies in ``region_mask`` (where corners are known; None: everywhere) and is not an
      unmatched detection within ``tol_px`` of a don't-care point (a real corner without
      ground truth, e.g. a checkerboard corner on a room edge). Banded by the detection's
      incidence. A second detection of a corner already matched is a false positive.

    Args:
        det_xy: ``[M, 2]`` detections, pixels (x = column, y = row).
        det_bearings: ``[M, 3]`` their bearings (only their incidence is used).
        gt_xy: ``[N, 2]`` true corners, pixels.
        gt_incidence: ``[N]`` their incidence, radians.
        tol_px: matching tolerance, pixels.
        ring_tol_px: ``[N]`` per-corner tolerances (e.g. the sampling ring's radius there).
        region_mask: ``[H, W]`` bool, where detections count for precision.
        dont_care_xy: ``[K, 2]`` pixels of corners that neither count nor penalise.

    Returns:
        ``{band name or "all": DetectionScores}``.

    Raises:
        ParameterError: mismatched shapes or a non-positive tolerance.
    """
    det_xy = np.asarray(det_xy, dtype=np.float64).reshape(-1, 2)
    gt_xy = np.asarray(gt_xy, dtype=np.float64).reshape(-1, 2)
    gt_band = band_index(np.asarray(gt_incidence, dtype=np.float64).reshape(-1))
    det_band = band_index(_incidence(det_bearings))
    if det_band.shape[0] != det_xy.shape[0] or gt_band.shape[0] != gt_xy.shape[0]:
        raise ParameterError(
            f"{det_xy.shape[0]} detections with {det_band.shape[0]} bearings, "
            f"{gt_xy.shape[0]} true corners with {gt_band.shape[0]} incidences"
        )
    if not tol_px > 0:
        raise ParameterError(f"tol_px must be positive, got {tol_px}")
    di, gi, dist = greedy_match(det_xy, gt_xy, tol_px)
    ring_hit = np.zeros(gt_xy.shape[0], dtype=bool)
    if ring_tol_px is not None:
        ring = np.asarray(ring_tol_px, dtype=np.float64).reshape(-1)
        if ring.shape[0] != gt_xy.shape[0]:
            raise ParameterError(f"ring_tol_px has {ring.shape[0]} values for {gt_xy.shape[0]}")
        ring_hit[greedy_match(det_xy, gt_xy, ring)[1]] = True
    matched_det = np.zeros(det_xy.shape[0], dtype=bool)
    matched_det[di] = True
    counted = (
        np.ones(det_xy.shape[0], dtype=bool)
        if region_mask is None
        else mask_at(np.asarray(region_mask, dtype=bool), det_xy)
    )
    if dont_care_xy is not None and len(dont_care_xy) and (~matched_det).any():
        free = np.flatnonzero(~matched_det)
        dc = np.asarray(dont_care_xy, dtype=np.float64).reshape(-1, 2)
        near = np.zeros(free.size, dtype=bool)
        for s in range(0, free.size, 4096):
            d = np.linalg.norm(det_xy[free[s : s + 4096], None] - dc[None], axis=2)
            near[s : s + 4096] = (d <= tol_px).any(axis=1)
        counted[free[near]] = False
    out = {}
    for b, name in [(i, n) for i, (n, _, _) in enumerate(BANDS)] + [(None, "all")]:
        g = np.ones_like(gt_band, bool) if b is None else gt_band == b
        d = np.ones_like(det_band, bool) if b is None else det_band == b
        m = g[gi]
        errs = dist[m]
        out[name] = DetectionScores(
            n_true=int(g.sum()),
            n_detections=int((d & counted).sum()),
            n_matched=int(m.sum()),
            recall=_ratio(m.sum(), g.sum()),
            recall_ring=_ratio(ring_hit[g].sum(), g.sum())
            if ring_tol_px is not None
            else float("nan"),
            precision=_ratio((d & counted & matched_det).sum(), (d & counted).sum()),
            error_mean_px=float(errs.mean()) if errs.size else float("nan"),
            error_median_px=float(np.median(errs)) if errs.size else float("nan"),
        )
    return out


def in_valid_region(
    model: CameraModel, bearings: np.ndarray, valid_mask: np.ndarray | None = None
) -> np.ndarray:
    """``[N]`` bool: bearings whose projection is a valid pixel of ``model``'s image."""
    b = np.asarray(bearings, dtype=np.float64).reshape(-1, 3)
    mask = model.valid_mask() if valid_mask is None else np.asarray(valid_mask, dtype=bool)
    finite = np.isfinite(b).all(axis=1)
    out = np.zeros(b.shape[0], dtype=bool)
    if finite.any():
        xy, ok = model.project(b[finite])
        out[finite] = ok & mask_at(mask, xy)
    return out


def repeatability(
    bearings1: np.ndarray,
    bearings2: np.ndarray,
    *,
    model1: CameraModel,
    model2: CameraModel,
    tol_rad: float,
    rotation_12: np.ndarray | None = None,
    bearings1_in_2: np.ndarray | None = None,
    bearings2_in_1: np.ndarray | None = None,
    valid_mask1: np.ndarray | None = None,
    valid_mask2: np.ndarray | None = None,
) -> dict[str, RepeatabilityScores]:
    """Repeatability of detections between two views of a known relative motion.

    View-1 bearings are mapped into view 2 (``R12 @ b1`` for a pure rotation, or the
    given ``bearings1_in_2`` for a motion with known depth, see
    :func:`render.transfer_bearings`), and view-2 bearings back into view 1. Only
    detections inside both views' valid regions count; they are matched one-to-one
    within ``tol_rad`` on the sphere and ``repeatability = matches / min(n1, n2)``.
    Bands use the incidence in view 1 (of the view-1 detection for matches and ``n1``,
    of the mapped view-2 detection for ``n2``).

    Args:
        bearings1: ``[M, 3]`` view-1 detection bearings (camera-1 frame).
        bearings2: ``[N, 3]`` view-2 detection bearings (camera-2 frame).
        model1: the camera model of view 1 (for its valid region).
        model2: the camera model of view 2.
        tol_rad: angular matching tolerance, radians (e.g. ``3 / model.focal_px``).
        rotation_12: ``[3, 3]`` R12 with ``b2 = R12 @ b1``.
        bearings1_in_2: ``[M, 3]`` view-1 detections mapped into view 2 (instead of R12).
        bearings2_in_1: ``[N, 3]`` view-2 detections mapped into view 1 (instead of R12).
        valid_mask1: ``[H, W]`` valid region of view 1 (default: ``model1.valid_mask()``).
        valid_mask2: likewise for view 2.

    Returns:
        ``{band name or "all": RepeatabilityScores}``.

    Raises:
        ParameterError: neither a rotation nor both mapped sets, or a bad tolerance.
    """
    b1 = np.asarray(bearings1, dtype=np.float64).reshape(-1, 3)
    b2 = np.asarray(bearings2, dtype=np.float64).reshape(-1, 3)
    if not tol_rad > 0:
        raise ParameterError(f"tol_rad must be positive, got {tol_rad}")
    if rotation_12 is not None:
        rot = np.asarray(rotation_12, dtype=np.float64)
        if rot.shape != (3, 3):
            raise ParameterError(f"rotation_12 must be 3x3, got {rot.shape}")
        b12, b21 = b1 @ rot.T, b2 @ rot
    elif bearings1_in_2 is not None and bearings2_in_1 is not None:
        b12 = np.asarray(bearings1_in_2, dtype=np.float64).reshape(-1, 3)
        b21 = np.asarray(bearings2_in_1, dtype=np.float64).reshape(-1, 3)
        if b12.shape != b1.shape or b21.shape != b2.shape:
            raise ParameterError("mapped bearings must have the shapes of the originals")
    else:
        raise ParameterError("give rotation_12, or both bearings1_in_2 and bearings2_in_1")
    m1 = model1.valid_mask() if valid_mask1 is None else valid_mask1
    m2 = model2.valid_mask() if valid_mask2 is None else valid_mask2
    keep1 = in_valid_region(model1, b1, m1) & in_valid_region(model2, b12, m2)
    keep2 = in_valid_region(model2, b2, m2) & in_valid_region(model1, b21, m1)
    i1, i2 = np.flatnonzero(keep1), np.flatnonzero(keep2)
    ia, _, _ = greedy_match(b12[i1], b2[i2], tol_rad, angular=True)
    band1 = band_index(_incidence(b1[i1]))
    band2 = band_index(_incidence(b21[i2]))
    out = {}
    for b, name in [(i, n) for i, (n, _, _) in enumerate(BANDS)] + [(None, "all")]:
        n1 = band1.size if b is None else int((band1 == b).sum())
        n2 = band2.size if b is None else int((band2 == b).sum())
        nm = ia.size if b is None else int((band1[ia] == b).sum())
        out[name] = RepeatabilityScores(n1, n2, nm, _ratio(nm, min(n1, n2)))
    return out
