"""FAST on the sphere at several scales: an image pyramid, each level its own lens model.

Level ``l`` is the image resized by ``1 / scale_factor**l`` (``cv2.resize`` with
``INTER_AREA``) and the camera model scaled the same way
(:meth:`~spherefast_warp.camera.CameraModel.scaled`: a pixel of the level has the bearing
of the same point of the full image), so each level's ring follows the lens at its own
resolution. One :class:`~spherefast_warp.SphereFast` per level is built once. Its
keypoints come back in full-resolution pixels (``x = (x_l + 0.5) s - 0.5`` with ``s =
scale_factor**l``, the keypoint's :attr:`~spherefast_warp.keypoints.Keypoints.scales`)
with the level's bearings, which are already in the one camera frame.

The budget: level ``l`` may keep ``max_keypoints * a_l / sum(a)`` keypoints with ``a_l =
s^-2`` (its share of the pixels, as ORB shares its features; the rounding remainder goes
to level 0), each level spreading its share by its own ``spread``.

Non-maximum suppression across scales, on the sphere: with keypoints ordered best first
(score, then finer level, then row, then column), one is dropped when a better keypoint
of another level lies within ``nms_radius`` pixels of the coarser of the two levels,
measured as an angle: ``nms_radius * max(s_i, s_j) * ifov``, where ``ifov`` is the angle a
full-resolution pixel spans at the keypoint (from the model, the smaller of its two axes).
As in FAST's own suppression, the better one counts whether or not it is dropped itself,
so every keypoint decides alone (no chain of decisions). Keypoints of one level never
suppress each other here (the detector already did).

References:
    E. Rublee et al., "ORB: an efficient alternative to SIFT or SURF", ICCV 2011 (the
    level budget); E. Rosten and T. Drummond, ECCV 2006 (FAST).
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from .camera.base import CameraModel
from .config import DetectorConfig
from .detector import SphereFast
from .errors import ParameterError
from .images import to_gray_u8
from .keypoints import Keypoints

#: Default cross-scale suppression radius, in pixels of the coarser level (a corner found
#: at two levels lies within about one coarse pixel of itself).
DEFAULT_NMS_RADIUS = 2.0


class SphereFastPyramid:
    """FAST corners on the sphere at ``levels`` scales, suppressed across scales.

    Args:
        model: the camera model of the full-resolution image.
        config: detector options for every level (None: the defaults); keyword
            ``overrides`` replace single options, as for :class:`~spherefast_warp.SphereFast`.
        levels: number of levels, 1..16 (1: exactly :class:`~spherefast_warp.SphereFast`).
        scale_factor: size ratio between consecutive levels, in (1, 4].
        nms_radius: cross-scale suppression radius, pixels of the coarser level (0: off).
        mask: ``[H, W]`` detection mask (resized to each level, nearest), ``"auto"`` or None.
        device: Warp device of every level.

    Raises:
        ParameterError: an option out of range; as :class:`~spherefast_warp.SphereFast`.
        CalibrationError: a level too small for the model.

    Example:
        >>> import cv2, numpy as np
        >>> from spherefast_warp import EquidistantModel
        >>> cam = EquidistantModel.from_fov(190.0, size_hw=(240, 320))
        >>> img = np.zeros((240, 320), np.uint8); img[80:160, 120:200] = 200
        >>> img = cv2.GaussianBlur(img, (0, 0), 2.0)
        >>> pyr = SphereFastPyramid(cam, levels=2, threshold=30, device="cpu")
        >>> kps = pyr.detect(img)  # the square's corners, found at both levels, kept once
        >>> len(kps), kps.scales.tolist()  # at the coarse level, where they score higher
        (4, [2.0, 2.0, 2.0, 2.0])
    """

    def __init__(
        self,
        model: CameraModel,
        config: DetectorConfig | None = None,
        *,
        levels: int = 3,
        scale_factor: float = 2.0,
        nms_radius: float = DEFAULT_NMS_RADIUS,
        mask: np.ndarray | str | None = None,
        device: str | None = None,
        **overrides: Any,
    ) -> None:
        if not isinstance(levels, int) or isinstance(levels, bool) or not 1 <= levels <= 16:
            raise ParameterError(f"levels must be an integer in 1..16, got {levels!r}")
        if not (isinstance(scale_factor, (int, float)) and 1.0 < scale_factor <= 4.0):
            raise ParameterError(f"scale_factor must be in (1, 4], got {scale_factor!r}")
        if not (isinstance(nms_radius, (int, float)) and 0.0 <= nms_radius <= 64.0):
            raise ParameterError(f"nms_radius must be in [0, 64] pixels, got {nms_radius!r}")
        self.model = model
        self.scale_factor = float(scale_factor)
        self.nms_radius = float(nms_radius)
        self.scales = [self.scale_factor**level for level in range(levels)]
        self.detectors: list[SphereFast] = []
        for s in self.scales:
            m = model if s == 1.0 else model.scaled(1.0 / s)
            level_mask: Any = mask
            if isinstance(mask, np.ndarray) and s != 1.0:
                level_mask = _resize(
                    np.asarray(mask, np.uint8), 1 / s, m.size_hw, cv2.INTER_NEAREST
                )
            self.detectors.append(
                SphereFast(m, config, mask=level_mask, device=device, **overrides)
            )
        self.config = self.detectors[0].config

    @property
    def levels(self) -> int:
        return len(self.detectors)

    def budgets(self, max_keypoints: int) -> list[int]:
        """Each level's share of ``max_keypoints`` (by its pixels; at least 1 each)."""
        area = np.array([s**-2 for s in self.scales])
        share = [max(1, math.floor(max_keypoints * a / area.sum())) for a in area[1:]]
        return [max(1, max_keypoints - sum(share)), *share]

    def detect(self, image: Any, **overrides: Any) -> Keypoints:
        """Detect corners at every level, in full-resolution pixels.

        Args:
            image: as for :meth:`SphereFast.detect <spherefast_warp.SphereFast.detect>`.
            overrides: per-frame options, as there (``max_keypoints`` is shared among the
                levels, see the module docstring).

        Returns:
            :class:`~spherefast_warp.keypoints.Keypoints` best score first, with
            ``scales``; ``total`` counts the keypoints left after the cross-scale
            suppression, ``truncated`` is True when a level or the final cut dropped any.

        Raises:
            ImageShapeError, ParameterError: as :meth:`SphereFast.detect`.
        """
        first = self.detectors[0]
        if self.levels == 1:
            return first.detect(image, **overrides)
        gray = to_gray_u8(image, self.model.size_hw)
        budget = first.config.with_frame(**overrides).max_keypoints
        parts, truncated = [], False
        for level, (det, s, k) in enumerate(zip(self.detectors, self.scales, self.budgets(budget))):
            img = gray if level == 0 else _resize(gray, 1 / s, det.model.size_hw, cv2.INTER_AREA)
            kps = det.detect(img, **{**overrides, "max_keypoints": k})
            truncated |= kps.truncated
            parts.append((level, s, kps))
        xy = np.concatenate([(p.xy + 0.5) * s - 0.5 for _, s, p in parts]).astype(np.float32)
        pixels = np.concatenate([np.rint((p.pixels + 0.5) * s - 0.5) for _, s, p in parts])
        bearings = np.concatenate([p.bearings for _, _, p in parts])
        scores = np.concatenate([p.scores for _, _, p in parts])
        scales = np.concatenate([np.full(len(p), s, np.float32) for _, s, p in parts])
        levels = np.concatenate([np.full(len(p), lv) for lv, _, p in parts])
        order = np.lexsort((pixels[:, 0], pixels[:, 1], levels, -scores))
        # still best first: _suppress returns increasing indices into the ordered arrays
        keep = order[self._suppress(xy[order], bearings[order], scales[order], levels[order])]
        total = len(keep)
        keep = keep[:budget]
        return Keypoints(
            xy=xy[keep],
            bearings=bearings[keep],
            scores=scores[keep],
            pixels=pixels[keep].astype(np.int32),
            truncated=truncated or total > budget,
            total=total,
            image_size_hw=first.model.size_hw,
            scales=scales[keep],
        )

    def _suppress(
        self, xy: np.ndarray, bearings: np.ndarray, scales: np.ndarray, levels: np.ndarray
    ) -> np.ndarray:
        """Indices (into these best-first arrays) kept by the cross-scale suppression: a
        keypoint goes when a better one (earlier here) of another level is near it, kept
        or not, as FAST's own suppression compares a pixel with every neighbour."""
        n = len(xy)
        if n == 0 or self.nms_radius == 0:
            return np.arange(n)
        i, j = _pairs_within(xy, 2.0 * self.nms_radius * float(scales.max()))
        pair = (j < i) & (levels[i] != levels[j])
        i, j = i[pair], j[pair]
        b = bearings.astype(np.float64)
        cosang = np.clip(np.einsum("ij,ij->i", b[i], b[j]), -1.0, 1.0)
        limit = self.nms_radius * np.maximum(scales[i], scales[j]) * _ifov(self.model, xy)[i]
        dropped = np.zeros(n, bool)
        dropped[i[np.arccos(cosang) < limit]] = True
        return np.flatnonzero(~dropped)


def _pairs_within(xy: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Every ordered pair ``(i, j)``, ``i != j``, of points in the same or neighbouring
    ``radius``-pixel grid cells (a superset of the pairs closer than ``radius``)."""
    cell = max(radius, 1.0)
    k = np.floor(xy / cell).astype(np.int64)
    big = int(k[:, 1].max() - k[:, 1].min()) + 3
    ky = k[:, 1] - k[:, 1].min() + 1
    ids = k[:, 0] * big + ky
    srt = np.argsort(ids, kind="stable")
    sid = ids[srt]
    out_i, out_j = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            t = (k[:, 0] + dx) * big + ky + dy
            lo, hi = np.searchsorted(sid, t, "left"), np.searchsorted(sid, t, "right")
            cnt = hi - lo
            total = int(cnt.sum())
            if total == 0:
                continue
            first = np.repeat(lo - (np.cumsum(cnt) - cnt), cnt)
            out_i.append(np.repeat(np.arange(len(xy)), cnt))
            out_j.append(srt[np.arange(total) + first])
    i, j = np.concatenate(out_i), np.concatenate(out_j)
    return i[i != j], j[i != j]


def _resize(image: np.ndarray, factor: float, size_hw: tuple[int, int], interpolation: int):
    """``image`` resized by ``factor``: with ``fx = fy = factor`` (no ``dsize``) OpenCV maps
    pixels with exactly that factor, as :meth:`CameraModel.scaled` assumes, and rounds
    the size as it does."""
    out = cv2.resize(image, None, fx=factor, fy=factor, interpolation=interpolation)
    if out.shape[:2] != tuple(size_hw):  # pragma: no cover - a change of OpenCV's rounding
        raise ParameterError(f"cv2.resize gave {out.shape[:2]}, the scaled model {size_hw}")
    return out


def _ifov(model: CameraModel, xy: np.ndarray) -> np.ndarray:
    """Angle (radians) that one full-resolution pixel spans at each point: the smaller of
    the steps along x and y, so the suppression radius is at most ``nms_radius`` coarse
    pixels in every direction (a fisheye's rim squeezes one direction far more)."""
    p = xy.astype(np.float64)
    b0 = model.unproject(p)[0]
    out = np.full(len(p), np.inf)
    for d in ((1.0, 0.0), (0.0, 1.0)):
        b1 = model.unproject(p + np.array(d))[0]
        out = np.minimum(out, np.arccos(np.clip(np.sum(b0 * b1, axis=1), -1.0, 1.0)))
    return np.nan_to_num(out, nan=0.0, posinf=0.0)
