"""The one renderer of detections: dots at sub-pixel positions and a legible label."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from spherefast_warp.overlay import GREEN, YELLOW, draw_keypoints, draw_label


def _label_pixels(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(text, outline) masks: pixels near the label colour, and the dark ones."""
    text = np.abs(image.astype(int) - YELLOW).max(axis=2) < 60
    outline = image.max(axis=2) < 60
    return text, outline


@pytest.mark.parametrize("width", [320, 1500])  # the label scales with the image
def test_the_outline_surrounds_every_glyph_on_a_bright_image(width):
    """Outline and text share one origin: no text pixel touches the white background.

    Drawn as a thicker copy of the text, the outline drifted right glyph by glyph (OpenCV
    widens the advance with the thickness), and "OpenCV FAST: 2846" read as "28466".
    """
    out = np.full((200, width, 3), 255, np.uint8)
    draw_label(out, "OpenCV FAST: 2846")
    text, outline = _label_pixels(out)
    assert text.sum() > 100
    white = out.min(axis=2) > 200
    near_text = cv2.dilate(text.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert not (near_text & white).any()
    # ... and the outline hugs the text: every outline pixel is within 3 px of a glyph
    near = cv2.dilate(text.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    assert outline.any() and not (outline & ~near).any()
    # the text's glyphs are where a plain 1-px rendering of the same string puts them
    alone = np.zeros(out.shape[:2], np.uint8)
    scale = max(0.5, width / 900.0)
    cv2.putText(
        alone,
        "OpenCV FAST: 2846",
        (8, int(24 * scale) + 4),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        255,
        1,
        cv2.LINE_AA,
    )
    cols = np.flatnonzero(text.any(axis=0))
    ref = np.flatnonzero((alone > 128).any(axis=0))
    assert abs(int(cols.max()) - int(ref.max())) <= 1


def test_draw_keypoints_puts_dots_at_subpixel_positions_and_keeps_the_input():
    gray = np.zeros((40, 60), np.uint8)
    out = draw_keypoints(gray, np.array([[10.5, 20.0], [40.0, 5.25]]), label="2 kp")
    assert out.shape == (40, 60, 3) and not gray.any()
    assert tuple(out[20, 10]) == GREEN and tuple(out[5, 40]) == GREEN
    assert tuple(out[30, 30]) == (0, 0, 0)
    truth = draw_keypoints(gray, np.zeros((0, 2)), truth_xy=np.array([[30.0, 30.0]]))
    assert tuple(truth[30, 30]) == (0, 0, 255)  # ground truth: a red cross
