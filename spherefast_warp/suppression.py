"""Suppression of duplicate detections after the apex shift ("merge").

Strict 3x3 NMS keeps up to four detections around one checkerboard X-junction (one per
quadrant, ~0.8 ring radii off the junction) and two or three along strongly curved
corners. After the apex shift they land within about a pixel of each other. The merge
keeps a detection only when no better one lies within ``radius`` pixels of its
(shifted) position. It is order-independent (not greedy), so it is deterministic, and
its cost grows with the number of detections, not with the image.
"""

from __future__ import annotations

import numpy as np

from .keypoints import Keypoints


def merge_mask(xy: np.ndarray, radius: float, size_hw: tuple[int, int]) -> np.ndarray:
    """``[N]`` bool: which of ``xy`` (sorted best first) have no better one within ``radius``.

    Distances are between positions rounded to the pixel grid (so two detections that
    round to the same pixel are always within the radius: the better survives). Work is
    proportional to the number of detections, not to the image: detections are bucketed
    into cells of ``ceil(radius)`` pixels and compared with those of the 3x3 cells around.
    """
    n = int(xy.shape[0])
    keep = np.ones(n, dtype=bool)
    if n < 2 or radius <= 0:
        return keep
    h, w = size_hw
    px = np.clip(np.rint(xy[:, 0]), 0, w - 1).astype(np.int64)
    py = np.clip(np.rint(xy[:, 1]), 0, h - 1).astype(np.int64)
    cell = max(1, int(np.ceil(radius)))
    ncols = w // cell + 3
    key = (py // cell + 1) * ncols + (px // cell + 1)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    r2 = radius * radius + 1e-9
    # Each unordered pair of neighbouring cells once: the cell itself and 4 of its 8
    # neighbours; every close pair found suppresses its worse member (higher index).
    for dy, dx in ((0, 0), (0, 1), (1, -1), (1, 0), (1, 1)):
        target = key + dy * ncols + dx
        lo = np.searchsorted(sorted_key, target, side="left")
        counts = np.searchsorted(sorted_key, target, side="right") - lo
        total = int(counts.sum())
        if total == 0:
            continue
        i = np.repeat(np.arange(n), counts)
        starts = np.repeat(lo - (np.cumsum(counts) - counts), counts)
        other = order[starts + np.arange(total)]
        d2 = (px[i] - px[other]) ** 2 + (py[i] - py[other]) ** 2
        close = (d2 <= r2) & (other != i)
        keep[np.maximum(i[close], other[close])] = False
    return keep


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
