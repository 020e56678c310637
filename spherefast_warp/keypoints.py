"""The immutable result of one detection."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
        scores: ``[N]`` float32 FAST scores (OpenCV's definition: the largest threshold
            at which the point is still a corner; fractional for interpolated rings).
        pixels: ``[N, 2]`` int32 pixel where the segment test fired (before apex shift).
        truncated: True when more corners passed NMS than ``max_keypoints``.
        total: number of corners that passed NMS before truncation.
        image_size_hw: size of the image they were found in.
    """

    xy: np.ndarray
    bearings: np.ndarray
    scores: np.ndarray
    pixels: np.ndarray
    truncated: bool
    total: int
    image_size_hw: tuple[int, int]

    def __post_init__(self) -> None:
        for name in ("xy", "bearings", "scores", "pixels"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))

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
            self.xy[:k], self.bearings[:k], self.scores[:k], self.pixels[:k],
            self.truncated or k < len(self), self.total, self.image_size_hw,
        )  # fmt: skip
