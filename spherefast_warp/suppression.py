"""Suppression of duplicate detections after the apex shift ("merge").

Strict 3x3 NMS keeps up to four detections around one checkerboard X-junction (one per
quadrant, ~0.8 ring radii off the junction) and two or three along strongly curved
corners. After the apex shift they land within about a pixel of each other. The merge
keeps a detection only when no better one lies within ``radius`` pixels of its
(shifted) position. It is order-independent (not greedy), so it is deterministic and
cheap: one scatter of keys into a raster, one max-filter, one gather.
"""

from __future__ import annotations

import cv2
import numpy as np

from .keypoints import Keypoints


def merge_mask(xy: np.ndarray, radius: float, size_hw: tuple[int, int]) -> np.ndarray:
    """``[N]`` bool: which of ``xy`` (sorted best first) have no better one within ``radius``.

    Two detections that round to the same pixel are always within the radius: the
    better survives.
    """
    n = int(xy.shape[0])
    if n == 0 or radius <= 0:
        return np.ones(n, dtype=bool)
    h, w = size_hw
    key = (n - np.arange(n)).astype(np.float32)  # exact in float32 up to 2**24 points
    xi = np.clip(np.rint(xy[:, 0]).astype(np.int64), 0, w - 1)
    yi = np.clip(np.rint(xy[:, 1]).astype(np.int64), 0, h - 1)
    raster = np.zeros((h, w), dtype=np.float32)
    np.maximum.at(raster, (yi, xi), key)
    r = int(np.ceil(radius))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    disk = (np.hypot(yy, xx) <= radius + 1e-9).astype(np.uint8)
    best = cv2.dilate(raster, disk)
    return best[yi, xi] == key


def merge_keypoints(kps: Keypoints, radius: float) -> Keypoints:
    """The keypoints that survive :func:`merge_mask` (order kept)."""
    keep = merge_mask(kps.xy, radius, kps.image_size_hw)
    if keep.all():
        return kps
    return Keypoints(
        xy=kps.xy[keep],
        bearings=kps.bearings[keep],
        scores=kps.scores[keep],
        pixels=kps.pixels[keep],
        truncated=kps.truncated,
        total=kps.total,
        image_size_hw=kps.image_size_hw,
    )
