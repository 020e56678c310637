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
