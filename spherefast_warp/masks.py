"""Detection masks: where a camera's pixels see the scene.

A fisheye's image circle ends in black, and a catadioptric camera has a central blind
spot; where the scene meets that border the segment test fires on corners that are not
in the world. A mask (non-zero = detect here) keeps them out; the calibration files of
most toolboxes do not carry one, so it comes from a file or from a frame.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from .errors import ImageShapeError, ParameterError
from .images import to_gray_u8


def load_mask(path: str | os.PathLike[str], size_hw: tuple[int, int] | None = None) -> np.ndarray:
    """A mask image (any format OpenCV reads; non-zero = detect) as ``[H, W]`` bool.

    Raises:
        ParameterError: the file cannot be read.
        ImageShapeError: its size differs from ``size_hw``.
    """
    img = cv2.imread(os.fspath(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ParameterError(f"cannot read mask image {path}")
    if size_hw is not None and img.shape != tuple(size_hw):
        raise ImageShapeError(
            f"mask {path} is {img.shape[1]}x{img.shape[0]} but the camera is "
            f"{size_hw[1]}x{size_hw[0]} (width x height)"
        )
    return img > 0


def image_circle_mask(image: np.ndarray, *, dark_level: int = 10, margin_px: int = 4) -> np.ndarray:
    """Estimate a fisheye's image circle from one frame, as ``[H, W]`` bool.

    The largest connected region brighter than ``dark_level`` is taken as the lens's
    image, its convex hull filled (dark scene parts inside it stay in) and shrunk by
    ``margin_px`` so that the border itself is not tested.

    Raises:
        ImageShapeError: not an image.
        ParameterError: ``dark_level`` or ``margin_px`` out of range.
    """
    if not 0 <= dark_level < 255 or not 0 <= margin_px <= 64:
        raise ParameterError(f"dark_level must be in 0..254 and margin_px in 0..64, got "
                             f"{dark_level}, {margin_px}")  # fmt: skip
    gray = to_gray_u8(image)
    bright = (gray > dark_level).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(bright, connectivity=8)
    if count <= 1:
        return np.ones(gray.shape, dtype=bool)
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    hull = cv2.convexHull(cv2.findNonZero((labels == largest).astype(np.uint8)))
    mask = np.zeros(gray.shape, dtype=np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    if margin_px:
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1,) * 2)
        mask = cv2.erode(mask, disk, borderValue=0)
    return mask.astype(bool)
