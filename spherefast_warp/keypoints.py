"""The immutable result of one detection."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .errors import ParameterError

#: ``cv2.KeyPoint.size`` of OpenCV's FAST: the 2 * 3 + 1 pixel footprint of its radius-3
#: circle, the ``planar`` ring.
FAST_KEYPOINT_SIZE = 7.0


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Keypoints:
    """Corners found in one image, sorted by score (descending), ties by row then column.

    Attributes:
        xy: ``[N, 2]`` float32 pixel positions, x = column, y = row.
        bearings: ``[N, 3]`` float32 unit vectors in the OpenCV camera frame.
        scores: ``[N]`` float32 FAST scores, ``min |sample - centre| - 1`` over the best
            arc, grey levels: for the planar ring OpenCV's score (the largest threshold at
            which the point is still a corner); fractional, and above ``threshold - 1``,
            for interpolated rings (README, "Scores").
        pixels: ``[N, 2]`` int32 pixel where the segment test fired (before apex shift).
        truncated: True when more corners passed NMS than ``max_keypoints``.
        total: number of corners that passed NMS before truncation.
        image_size_hw: size of the image they were found in.
        scales: ``[N]`` float32 scale of each keypoint: the pyramid level's pixel size in
            pixels of ``image_size_hw`` (1 for a single-scale detection, the default;
            :class:`~spherefast_warp.pyramid.SphereFastPyramid` sets it).

    :meth:`to_cv2` gives them as ``cv2.KeyPoint``; :meth:`top` and :meth:`select` subsets.
    """

    xy: np.ndarray
    bearings: np.ndarray
    scores: np.ndarray
    pixels: np.ndarray
    truncated: bool
    total: int
    image_size_hw: tuple[int, int]
    scales: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("xy", "bearings", "scores", "pixels"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        n = int(self.scores.shape[0])
        scales = np.ones(n, np.float32) if self.scales is None else self.scales
        scales = np.asarray(scales, dtype=np.float32).reshape(-1)
        if scales.shape != (n,):
            raise ParameterError(f"scales must be [N] = [{n}] numbers, got shape {scales.shape}")
        object.__setattr__(self, "scales", _frozen(scales))

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @classmethod
    def empty(cls, size_hw: tuple[int, int]) -> Keypoints:
        return cls(
            xy=np.zeros((0, 2), np.float32),
            bearings=np.zeros((0, 3), np.float32),
            scores=np.zeros(0, np.float32),
            pixels=np.zeros((0, 2), np.int32),
            truncated=False,
            total=0,
            image_size_hw=size_hw,
        )

    def top(self, k: int) -> Keypoints:
        """The ``k`` best-scoring keypoints (they are already sorted)."""
        return Keypoints(
            self.xy[:k],
            self.bearings[:k],
            self.scores[:k],
            self.pixels[:k],
            self.truncated or k < len(self),
            self.total,
            self.image_size_hw,
            self.scales[:k],  # type: ignore[index]
        )

    def select(self, index: Any) -> Keypoints:
        """The keypoints at ``index`` (``[M]`` ints or an ``[N]`` bool mask), in that order.

        ``truncated`` and ``total`` still describe the detection they came from.
        """
        idx = np.asarray(index)
        if idx.dtype != bool:
            idx = idx.astype(np.intp).reshape(-1)
        return Keypoints(
            self.xy[idx],
            self.bearings[idx],
            self.scores[idx],
            self.pixels[idx],
            self.truncated,
            self.total,
            self.image_size_hw,
            self.scales[idx],  # type: ignore[index]
        )

    def to_cv2(self, size: Any = FAST_KEYPOINT_SIZE, angles: Any = None) -> list[cv2.KeyPoint]:
        """These keypoints as OpenCV's ``cv2.KeyPoint``, best score first.

        Each gets ``pt`` = :attr:`xy` (pixels), ``response`` = its score, ``angle`` = -1
        (FAST measures no orientation: OpenCV's value for "unknown"), ``octave`` = 0 (one
        full-resolution image) and ``class_id`` = its index here, so that the keypoints a
        descriptor keeps (ORB drops those near the border) map back to :attr:`bearings`
        (:meth:`select`).

        Args:
            size: ``cv2.KeyPoint.size``, the diameter of the neighbourhood in pixels of
                the keypoint's own scale: one number for all, or ``[N]`` numbers; each is
                multiplied by the keypoint's :attr:`scales` (pixels of this image). The
                default, 7, is what OpenCV's ``FastFeatureDetector`` reports for its
                radius-3 circle; :class:`~spherefast_warp.feature2d.SphereFastFeature2D`
                passes each keypoint's own ring diameter.
            angles: ``[N]`` ``cv2.KeyPoint.angle`` values, degrees in [0, 360) (x right, y
                down, OpenCV's convention), e.g. ``Features.image_angles``
                (:mod:`spherefast_warp.features`); None: -1 for all (unknown).

        Raises:
            ParameterError: ``size`` is neither one number nor ``[N]`` numbers, or one of
                them is not positive and finite.

        Example:
            >>> import numpy as np
            >>> kps = Keypoints(
            ...     xy=np.array([[10.5, 20.0]], np.float32),
            ...     bearings=np.array([[0.0, 0.0, 1.0]], np.float32),
            ...     scores=np.array([42.0], np.float32), pixels=np.array([[10, 20]], np.int32),
            ...     truncated=False, total=1, image_size_hw=(480, 640))
            >>> k = kps.to_cv2()[0]
            >>> k.pt, k.size, k.response, k.angle, k.octave, k.class_id
            ((10.5, 20.0), 7.0, 42.0, -1.0, 0, 0)
        """
        sizes = np.asarray(size, dtype=np.float64)
        if sizes.ndim == 0:
            sizes = np.full(len(self), float(sizes))
        if sizes.shape != (len(self),):
            raise ParameterError(
                f"size must be one number or [N] = [{len(self)}] numbers (one per keypoint), "
                f"got shape {sizes.shape}"
            )
        bad = ~(np.isfinite(sizes) & (sizes > 0))
        if bad.any():
            raise ParameterError(f"size must be positive pixels, got {sizes[bad][0]:g}")
        sizes = sizes * self.scales  # type: ignore[operator]
        if angles is None:
            ang = np.full(len(self), -1.0)
        else:
            ang = np.asarray(angles, dtype=np.float64).reshape(-1)
            if ang.shape != (len(self),) or not np.all(np.isfinite(ang)):
                raise ParameterError(
                    f"angles must be [N] = [{len(self)}] finite degrees, got shape {ang.shape}"
                )
        xy, scores = self.xy.tolist(), self.scores.tolist()
        return [
            cv2.KeyPoint(x, y, s, a, r, 0, i)
            for i, ((x, y), s, a, r) in enumerate(zip(xy, sizes.tolist(), ang.tolist(), scores))
        ]
