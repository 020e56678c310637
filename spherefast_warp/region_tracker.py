"""A camera's valid region kept current over a stream of its frames.

The service (one tracker per camera) and ``process`` (one per topic) feed every frame to
:meth:`ValidRegionTracker.update` and hand :attr:`ValidRegionTracker.region`'s mask to the
detector; the settled region costs a few hundred pixel reads per check.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .camera.base import CameraModel
from .errors import ParameterError
from .images import to_gray_u8
from .valid_region import DEFAULT_RING_RADIUS_PX, valid_region


class ValidRegionTracker:
    """Keeps a camera's valid region current over a stream of its frames.

    The region starts from the calibration alone. The first ``warmup_frames`` frames are
    accumulated (per-pixel maximum) and fitted after frames 1, 2, 4, ... and the last,
    so a usable mask exists from the first frame on. After that, every ``check_every``-th
    frame costs a few hundred pixel reads: the rim's outside must stay dark and its
    inside must light up at least once in a few checks. When either fails (another lens,
    a moved sensor, a changed crop) the warm-up starts again from that frame. While no
    circle was accepted (a full-frame lens), the tracker keeps accumulating one frame
    per check and refits at doubling intervals.

    A user mask is final: the tracker then never changes the region.

    Args:
        model: the camera model.
        user_mask: an ``[H, W]`` mask that replaces everything (see :func:`valid_region`).
        ring_radius_px: the sampling ring's reach (see :func:`valid_region`).
        warmup_frames: frames accumulated before the region is settled.
        check_every: frames between two checks of a settled region.
        seed: seeds the circle fits.

    Raises:
        ParameterError: see :func:`valid_region`; counts below 1.

    Example:
        >>> from spherefast_warp import EquidistantModel
        >>> cam = EquidistantModel.from_fov(190.0, (120, 160), margin_px=4.0)
        >>> tracker = ValidRegionTracker(cam, warmup_frames=2)
        >>> yy, xx = np.mgrid[0:120, 0:160]
        >>> frame = np.where(np.hypot(xx - 79.5, yy - 59.5) <= 56, 200, 0).astype(np.uint8)
        >>> tracker.update(frame), tracker.region.source
        (True, 'frames')
    """

    #: Checks over which the rim's inside must light up at least once.
    INSIDE_CHECKS = 8

    def __init__(
        self,
        model: CameraModel,
        *,
        user_mask: Any = None,
        ring_radius_px: float | np.ndarray = DEFAULT_RING_RADIUS_PX,
        warmup_frames: int = 8,
        check_every: int = 30,
        seed: int = 0,
    ) -> None:
        if warmup_frames < 1 or check_every < 1:
            raise ParameterError(
                f"warmup_frames and check_every must be >= 1, got {warmup_frames}, {check_every}"
            )
        self.model = model
        self._opts: dict[str, Any] = dict(ring_radius_px=ring_radius_px, seed=seed)
        self.region = valid_region(model, None, user_mask=user_mask, **self._opts)
        self._opts["calibration"] = self.region.area if user_mask is None else None
        self.warmup_frames, self.check_every = int(warmup_frames), int(check_every)
        self.frames = 0
        self.refits = 0
        self._restart()

    def _restart(self) -> None:
        self._acc: np.ndarray | None = None
        self._n_acc = 0
        self._since = 0
        self._next_fit = 1
        self._inside_max: np.ndarray | None = None
        self._inside_checks = 0

    def update(self, frame: np.ndarray) -> bool:
        """Take one frame (gray, BGR or BGRA, the model's size); True when
        :attr:`region` changed (a new mask to hand to the detector).

        Raises:
            ImageShapeError: not an image of the model's size.
        """
        self.frames += 1
        if self.region.source == "user":
            return False
        gray = to_gray_u8(frame, self.model.size_hw)
        self._since += 1
        settled = self._n_acc >= self.warmup_frames
        if not settled or self.region.outer is None:
            if settled and self._since % self.check_every:
                return False
            self._acc = gray.copy() if self._acc is None else np.maximum(self._acc, gray)
            self._n_acc += 1
            if self._n_acc < self._next_fit:
                return False
            self._next_fit = (
                self._next_fit * 2 if self._n_acc < self.warmup_frames else self._n_acc * 2
            )
            if self._n_acc < self.warmup_frames and self._next_fit > self.warmup_frames:
                self._next_fit = self.warmup_frames
            return self._refit()
        if self._since % self.check_every:
            return False
        if self._rim_changed(gray):
            self._restart()
            self._acc, self._n_acc, self._next_fit = gray.copy(), 1, 2
            return self._refit()
        return False

    def _refit(self) -> bool:
        assert self._acc is not None
        self.refits += 1
        new = valid_region(self.model, self._acc, **self._opts)
        changed = new.source != self.region.source or not np.array_equal(new.mask, self.region.mask)
        self.region = new
        return changed

    def _rim_samples(self, gray: np.ndarray, offset_px: float) -> np.ndarray:
        c = self.region.outer
        assert c is not None
        h, w = gray.shape
        ang = np.linspace(0.0, 2 * math.pi, 360, endpoint=False)
        r = c.radius_px + offset_px
        px = np.round(c.centre_xy[0] + r * np.cos(ang)).astype(int)
        py = np.round(c.centre_xy[1] + r * np.sin(ang)).astype(int)
        seen = (px >= 0) & (px < w) & (py >= 0) & (py < h)
        out = np.full(ang.shape, np.nan)
        out[seen] = gray[py[seen], px[seen]]
        return out

    def _rim_changed(self, gray: np.ndarray) -> bool:
        """The cheap check: is the settled rim still where it was?"""
        c = self.region.outer
        assert c is not None
        dark_limit = max(2.0 * c.dark_grey, c.dark_grey + 16.0)
        reach = self.region.shrink_px
        outside = self._rim_samples(gray, reach + 4.0)
        seen = np.isfinite(outside)
        if seen.sum() >= 10 and float((outside[seen] > dark_limit).mean()) > 0.25:
            return True  # the border lit up: the image circle grew or moved
        inside = self._rim_samples(gray, -(reach + 2.0))
        self._inside_max = inside if self._inside_max is None else np.fmax(self._inside_max, inside)
        self._inside_checks += 1
        if self._inside_checks < self.INSIDE_CHECKS:
            return False
        lit = self._inside_max
        self._inside_max, self._inside_checks = None, 0
        seen = np.isfinite(lit)
        # the rim's inside stayed dark over all those checks: the circle shrank or moved
        return seen.sum() >= 10 and float((lit[seen] <= dark_limit).mean()) > 0.5
