"""Pictures of detections: green dots over the image, like the 2010 report's figures.

The one renderer of detections: ``spherefast detect -o``, ``spherefast demo`` and
``spherefast-service process --overlay`` all draw with :func:`draw_keypoints`.
"""

from __future__ import annotations

import cv2
import numpy as np

GREEN = (0, 220, 0)
RED = (0, 0, 255)
YELLOW = (0, 230, 230)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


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
        xy: ``[N, 2]`` pixel positions (x = column, y = row), drawn at sub-pixel precision.
        color: BGR colour of the detections.
        radius: dot radius, pixels.
        truth_xy: ``[M, 2]`` ground-truth corners, drawn as red crosses.
        label: text written in the top-left corner (yellow on a black outline).

    Example:
        >>> out = draw_keypoints(np.zeros((40, 60), np.uint8), np.array([[10.5, 20.0]]))
        >>> out.shape, tuple(int(v) for v in out[20, 10])
        ((40, 60, 3), (0, 220, 0))
    """
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    shift = 4  # sub-pixel drawing: coordinates in 1/16 px
    if truth_xy is not None:
        for x, y in np.asarray(truth_xy, dtype=np.float64):
            c = (int(round(x)), int(round(y)))
            cv2.drawMarker(out, c, RED, cv2.MARKER_CROSS, 7, 1)
    for x, y in np.asarray(xy, dtype=np.float64).reshape(-1, 2):
        centre = (int(round(x * (1 << shift))), int(round(y * (1 << shift))))
        cv2.circle(out, centre, radius << shift, color, -1, cv2.LINE_AA, shift)
    if label:
        draw_label(out, label)
    return out


def draw_label(out: np.ndarray, text: str, *, color: tuple[int, int, int] = YELLOW) -> None:
    """Write ``text`` into the top-left corner of the BGR image ``out``, in place.

    The black outline is the text's own mask grown by 2 px, so it surrounds every glyph
    exactly. (Drawing the outline as the same text at a larger thickness does not: OpenCV
    widens each glyph's advance with the thickness, so the thick copy drifts right of the
    thin one, and "2846" read as "28466" on bright images.)
    """
    scale = max(0.5, out.shape[1] / 900.0)
    org = (8, int(24 * scale) + 4)
    (w, h), base = cv2.getTextSize(text, _FONT, scale, 1)
    rows = slice(0, min(out.shape[0], org[1] + base + 4))
    cols = slice(0, min(out.shape[1], org[0] + w + 4))
    roi = out[rows, cols]
    alpha = np.zeros(roi.shape[:2], np.uint8)
    cv2.putText(alpha, text, org, _FONT, scale, 255, 1, cv2.LINE_AA)
    halo = cv2.dilate(alpha, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    blend = roi.astype(np.float32)
    for layer, colour in ((halo, (0, 0, 0)), (alpha, color)):
        a = layer[..., None].astype(np.float32) / 255.0
        blend = blend * (1.0 - a) + np.asarray(colour, np.float32) * a
    roi[...] = np.rint(blend).astype(np.uint8)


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
