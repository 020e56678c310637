"""Pictures of detections: green dots over the image, like the 2010 report's figures."""

from __future__ import annotations

import cv2
import numpy as np

GREEN = (0, 220, 0)
RED = (0, 0, 255)
YELLOW = (0, 230, 230)


def draw_keypoints(
    image: np.ndarray,
    xy: np.ndarray,
    *,
    color: tuple[int, int, int] = GREEN,
    radius: int = 2,
    truth_xy: np.ndarray | None = None,
    label: str | None = None,
) -> np.ndarray:
    """A BGR copy of ``image`` with detections (and optional red ground truth) drawn.

    Args:
        image: ``[H, W]`` gray or ``[H, W, 3]`` BGR uint8.
        xy: ``[N, 2]`` pixel positions (x = column, y = row).
        color: BGR colour of the detections.
        radius: dot radius, pixels.
        truth_xy: ``[M, 2]`` ground-truth corners, drawn as red crosses.
        label: text written in the top-left corner.
    """
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    shift = 4  # sub-pixel drawing: coordinates in 1/16 px
    if truth_xy is not None:
        for x, y in np.asarray(truth_xy, dtype=np.float64):
            c = (int(round(x)), int(round(y)))
            cv2.drawMarker(out, c, RED, cv2.MARKER_CROSS, 7, 1)
    for x, y in np.asarray(xy, dtype=np.float64):
        centre = (int(round(x * (1 << shift))), int(round(y * (1 << shift))))
        cv2.circle(out, centre, radius << shift, color, -1, cv2.LINE_AA, shift)
    if label:
        scale = max(0.5, out.shape[1] / 900.0)
        org = (8, int(24 * scale) + 4)
        cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, YELLOW, 1, cv2.LINE_AA)
    return out


def side_by_side(*panels: np.ndarray, gap: int = 6) -> np.ndarray:
    """Panels of equal height next to each other, separated by a white gap."""
    h = max(p.shape[0] for p in panels)
    parts = []
    for i, p in enumerate(panels):
        if p.shape[0] != h:
            p = cv2.copyMakeBorder(p, 0, h - p.shape[0], 0, 0, cv2.BORDER_CONSTANT)
        if i:
            parts.append(np.full((h, gap, 3), 255, np.uint8))
        parts.append(p)
    return np.hstack(parts)
