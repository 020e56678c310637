"""Validation and conversion of input images to the detector's 2-D uint8 gray."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from .errors import ImageShapeError


def to_gray_u8(image: Any, size_hw: tuple[int, int] | None = None) -> np.ndarray:
    """Return ``image`` as a C-contiguous ``[H, W]`` uint8 array.

    Accepts gray ``[H, W]`` (or ``[H, W, 1]``), BGR ``[H, W, 3]`` and BGRA ``[H, W, 4]``
    (colour is converted with OpenCV's weights). Values, by dtype:

    * uint8: used as they are.
    * other integers (int16, uint16, ...): grey levels; every value must lie in 0..255.
    * floats: every value must be finite and in [0, 255]. When the largest value is at
      most 1.0 the image is read as intensities in 0..1 (scikit-image's ``img_as_float``,
      OpenCV's float convention) and multiplied by 255; otherwise its values are grey
      levels 0..255. Both are then rounded to the nearest level. So an all-zero float
      image is black and one whose maximum is exactly 1.0 has white pixels; a float
      image of grey levels that never exceeds 1 (nearly black in 0..255) is read as
      0..1: give it as uint8 to keep its levels.

    Raises:
        ImageShapeError: not an array, wrong number of dimensions or channels, a dtype
            that is not a number (bool, complex, objects), integer values outside 0..255,
            float values that are NaN, infinite, negative or above 255, or (when
            ``size_hw`` is given) a size other than the calibration's.

    Example:
        >>> import numpy as np
        >>> to_gray_u8(np.array([[0.0, 0.5, 1.0]])).tolist()  # 0..1 floats
        [[0, 128, 255]]
        >>> to_gray_u8(np.array([[0.0, 2.0, 255.0]])).tolist()  # grey-level floats
        [[0, 2, 255]]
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
        img = _float_to_u8(img) if img.dtype.kind == "f" else _int_to_u8(img)
    if img.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = cv2.cvtColor(np.ascontiguousarray(img), code)
    return np.ascontiguousarray(img)


def _int_to_u8(img: np.ndarray) -> np.ndarray:
    if img.dtype.kind not in "iu":
        raise ImageShapeError(f"image dtype {img.dtype} is not convertible to uint8")
    lo, hi = int(img.min()), int(img.max())
    if lo < 0 or hi > 255:
        raise ImageShapeError(
            f"image dtype {img.dtype} has values in [{lo}, {hi}]; expected grey levels 0..255 "
            "(scale it to uint8 first)"
        )
    return img.astype(np.uint8)


def _float_to_u8(img: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(img)):
        raise ImageShapeError(f"image dtype {img.dtype} has non-finite values (NaN or inf)")
    lo, hi = float(img.min()), float(img.max())
    if lo < 0 or hi > 255:
        raise ImageShapeError(
            f"image dtype {img.dtype} has values in [{lo:g}, {hi:g}]; a float image must hold "
            "intensities in 0..1 or grey levels in 0..255 (scale it to uint8 first)"
        )
    # 0..1 when nothing exceeds 1. Read as grey levels instead, an image that dark (levels
    # 0 and 1 once rounded) has no FAST corner at any threshold: the rule loses none.
    scaled = img.astype(np.float32) * 255.0 if hi <= 1.0 else img
    return np.rint(scaled).astype(np.uint8)
