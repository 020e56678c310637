"""Detection masks: where a camera's pixels see the scene.

A fisheye's image circle ends in black, and a catadioptric camera has a central blind
spot; where the scene meets that border the segment test fires on corners that are not
in the world. A mask (non-zero = detect here) keeps them out; the calibration files of
most toolboxes do not carry one, so it comes from a file or from a frame.
"""

from __future__ import annotations

import os
from typing import Any

import cv2
import numpy as np

from .errors import ParameterError
from .images import to_gray_u8


def load_mask(path: str | os.PathLike[str], size_hw: tuple[int, int] | None = None) -> np.ndarray:
    """A mask image (any format OpenCV reads; non-zero = detect) as ``[H, W]`` bool.

    The one mask loader: ``spherefast detect --mask``, ``spherefast-service process
    --mask`` and the service's ``mask`` setting all read masks here. A colour file is
    read as grey.

    Raises:
        ParameterError: the file cannot be read, or its size differs from ``size_hw``
            (the message gives both sizes).
    """
    img = cv2.imread(os.fspath(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ParameterError(f"cannot read mask image {path}")
    return img > 0 if size_hw is None else check_mask(img, size_hw, name=f"mask {path}")


def check_mask(mask: Any, size_hw: tuple[int, int], *, name: str = "mask") -> np.ndarray:
    """``mask`` (non-zero = detect) validated against the camera's size, as ``[H, W]`` bool.

    Args:
        mask: a 2-D array of numbers or booleans (``[H, W, 1]`` is accepted too).
        size_hw: the camera's (height, width), pixels.
        name: how messages call the mask (e.g. its file).

    Raises:
        ParameterError: not an array of numbers (a string, None, objects), not 2-D (a
            scalar, a 1-D list, a 3-channel image: the message says which), non-finite
            values, or a size other than ``size_hw`` (the message gives both sizes).

    Example:
        >>> check_mask(np.ones((2, 3), np.uint8), (2, 3)).dtype
        dtype('bool')
    """
    h, w = (int(v) for v in size_hw)
    if isinstance(mask, (str, bytes)) or mask is None:
        raise ParameterError(f"{name} must be an [H, W] array, got {type(mask).__name__}")
    arr = np.asarray(mask)
    if arr.dtype.kind not in "biuf":
        raise ParameterError(f"{name} must hold numbers or booleans, got dtype {arr.dtype}")
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim == 3:
        raise ParameterError(
            f"{name} has {arr.shape[2]} channels; a mask is a single channel of the camera's "
            f"size, {w}x{h} (width x height): convert it to grey"
        )
    if arr.ndim != 2:
        raise ParameterError(
            f"{name} must be 2-D [H, W] = [{h}, {w}], got {arr.ndim}-D shape {arr.shape}"
        )
    if arr.shape != (h, w):
        raise ParameterError(
            f"{name} is {arr.shape[1]}x{arr.shape[0]} but the camera is {w}x{h} (width x height)"
        )
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} has non-finite values")
    return arr != 0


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
        mask = np.asarray(cv2.erode(mask, disk, borderValue=0), dtype=np.uint8)
    return mask.astype(bool)
