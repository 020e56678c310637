"""Suppression of duplicate detections after the apex shift ("merge").

Strict 3x3 NMS keeps up to four detections around one checkerboard X-junction (one per
quadrant, ~0.8 ring radii off the junction) and two or three along strongly curved
corners. After the apex shift they land within about a pixel of each other. The merge
keeps a detection only when no better one lies within ``radius`` pixels of its
(shifted) position, and moves each survivor to the mean of itself and the duplicates it
suppresses: around an X-junction the four shifted detections straddle the junction, so
their mean halves the localisation error (0.95 -> 0.39 px on the synthetic scenes, 1.08
-> 0.46 px on the real checkerboards when it was introduced; docs/evaluation.md has the current figures). The rule is order-independent
(not greedy), so it is deterministic, and its cost grows with the number of detections,
not with the image.
"""

from __future__ import annotations

import numpy as np


def close_pairs(
    xy: np.ndarray, radius: float, size_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i, j)``, ``i < j``, of positions within ``radius`` of each other.

    Distances are between positions rounded to the pixel grid (two detections that round
    to the same pixel are always a pair). Work is proportional to the number of
    detections, not to the image: they are bucketed into cells of ``ceil(radius)`` pixels
    and compared with those of the neighbouring cells.
    """
    n = int(xy.shape[0])
    empty = np.zeros(0, dtype=np.int64)
    if n < 2 or radius <= 0:
        return empty, empty
    h, w = size_hw
    px = np.clip(np.rint(xy[:, 0]), 0, w - 1).astype(np.int64)
    py = np.clip(np.rint(xy[:, 1]), 0, h - 1).astype(np.int64)
    cell = max(1, int(np.ceil(radius)))
    ncols = w // cell + 3
    key = (py // cell + 1) * ncols + (px // cell + 1)
    # Detections sorted by cell, with each cell's first index and count in dense tables.
    order = np.argsort(key, kind="stable")
    ncells = (h // cell + 3) * ncols
    per_cell = np.bincount(key, minlength=ncells)
    first = np.cumsum(per_cell) - per_cell
    r2 = radius * radius + 1e-9
    index = np.arange(n)
    found_i, found_j = [], []
    # Each unordered pair of neighbouring cells once: the cell itself and 4 of its 8
    # neighbours; within a cell each pair once (other > i).
    for dy, dx in ((0, 0), (0, 1), (1, -1), (1, 0), (1, 1)):
        target = key + dy * ncols + dx
        counts = per_cell[target]
        total = int(counts.sum())
        if total == 0:
            continue
        i = np.repeat(index, counts)
        starts = np.repeat(first[target] - (np.cumsum(counts) - counts), counts)
        other = order[starts + np.arange(total)]
        d2 = (px[i] - px[other]) ** 2 + (py[i] - py[other]) ** 2
        close = (d2 <= r2) & ((other > i) if (dy, dx) == (0, 0) else True)
        found_i.append(np.minimum(i[close], other[close]))
        found_j.append(np.maximum(i[close], other[close]))
    if not found_i:
        return empty, empty
    return np.concatenate(found_i), np.concatenate(found_j)


def merge_mask(xy: np.ndarray, radius: float, size_hw: tuple[int, int]) -> np.ndarray:
    """``[N]`` bool: which of ``xy`` (sorted best first) have no better one within ``radius``."""
    keep = np.ones(int(xy.shape[0]), dtype=bool)
    _, worse = close_pairs(xy, radius, size_hw)
    keep[worse] = False
    return keep


def merge_positions(
    xy: np.ndarray, radius: float, size_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`merge_mask`, and each survivor moved to the mean of itself and the
    detections within ``radius`` of it (the duplicates it suppresses)."""
    i, j = close_pairs(xy, radius, size_hw)
    keep = np.ones(int(xy.shape[0]), dtype=bool)
    keep[j] = False
    total = np.asarray(xy, dtype=np.float64).copy()
    count = np.ones(len(xy))
    np.add.at(total, i, xy[j])
    np.add.at(count, i, 1.0)
    return keep, (total / count[:, None]).astype(xy.dtype)
