"""Validation and conversion of input images to the detector's 2-D uint8 gray."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from .errors import ImageShapeError


def to_gray_u8(image: Any, size_hw: tuple[int, int] | None = None) -> np.ndarray:
    """Return ``image`` as a C-contiguous ``[H, W]`` uint8 array.

    Accepts uint8 gray ``[H, W]`` (or ``[H, W, 1]``), BGR ``[H, W, 3]`` and BGRA
    ``[H, W, 4]``; integer or float arrays whose values all lie in 0..255 are converted.

    Raises:
        ImageShapeError: not an array, wrong number of dimensions or channels, values out
            of 0..255, or (when ``size_hw`` is given) a size other than the calibration's.
    """
    if not isinstance(image, np.ndarray):
        raise ImageShapeError(f"image must be a numpy array, got {type(image).__name__}")
    img = image
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise ImageShapeError(
            f"image must be HxW gray or HxWx3 BGR / HxWx4 BGRA, got shape {image.shape}"
        )
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise ImageShapeError(f"image is empty (shape {image.shape})")
    if size_hw is not None and tuple(img.shape[:2]) != tuple(size_hw):
        raise ImageShapeError(
            f"image is {img.shape[1]}x{img.shape[0]} but the detector was built for "
            f"{size_hw[1]}x{size_hw[0]} (width x height)"
        )
    if img.dtype != np.uint8:
        if img.dtype.kind not in "iuf" or img.dtype.kind == "b":
            raise ImageShapeError(f"image dtype {img.dtype} is not convertible to uint8")
        if img.dtype.kind == "f" and not np.all(np.isfinite(img)):
            raise ImageShapeError("image has non-finite values")
        lo, hi = (float(img.min()), float(img.max())) if img.size else (0.0, 0.0)
        if lo < 0 or hi > 255:
            raise ImageShapeError(
                f"image dtype {img.dtype} has values in [{lo:g}, {hi:g}]; expected 0..255 "
                "(scale it to uint8 first)"
            )
        img = np.rint(img).astype(np.uint8) if img.dtype.kind == "f" else img.astype(np.uint8)
    if img.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = cv2.cvtColor(np.ascontiguousarray(img), code)
    return np.ascontiguousarray(img)
