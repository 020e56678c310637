"""The camera-model interface every lens model implements.

The sampling-ring LUT needs only two maps from a model: pixel -> unit bearing
(:meth:`CameraModel.unproject`) and bearing -> pixel (:meth:`CameraModel.project`), each
with a validity mask. Everything else here is derived from those two.

Conventions shared by every model:

* pixels are ``pixels_xy[N, 2]`` with x = column, y = row, 0-based, and integer
  coordinates at pixel centres;
* bearings are unit vectors ``[N, 3]`` in the OpenCV camera frame: x right, y down,
  z forward along the optical axis;
* the incidence of a ray is its angle from the optical axis, in radians.
"""

from __future__ import annotations

import abc
import hashlib
import json
from typing import Any

import numpy as np

from ..errors import CalibrationError


def as_points(values: Any, width: int, name: str) -> np.ndarray:
    """Return ``values`` as a float64 ``[N, width]`` array, or raise ``CalibrationError``."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == width:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != width:
        raise CalibrationError(f"{name} must have shape [N, {width}], got {arr.shape}")
    return arr


class CameraModel(abc.ABC):
    """A central camera: a bijection between valid pixels and unit bearings.

    Subclasses implement :meth:`unproject`, :meth:`project`, :attr:`principal_point_xy`,
    :attr:`focal_px`, :attr:`max_incidence` and :meth:`params`.
    """

    #: Image size as (height, width) in pixels.
    size_hw: tuple[int, int]

    @property
    @abc.abstractmethod
    def principal_point_xy(self) -> tuple[float, float]:
        """Where the optical axis meets the image, (x = column, y = row), pixels."""

    @property
    @abc.abstractmethod
    def focal_px(self) -> float:
        """Pixels per radian of incidence at the optical axis (|a0| for OCamCalib)."""

    @property
    @abc.abstractmethod
    def max_incidence(self) -> float:
        """Largest incidence (radians) inside the calibrated range."""

    @abc.abstractmethod
    def unproject(self, pixels_xy: Any) -> tuple[np.ndarray, np.ndarray]:
        """Lift pixels to unit bearings.

        Args:
            pixels_xy: ``[N, 2]`` pixel coordinates (x = column, y = row).

        Returns:
            ``(bearings [N, 3] float64, valid [N] bool)``; ``valid`` is False where the
            pixel lies outside the calibrated range (its bearing is then unreliable).
        """

    @abc.abstractmethod
    def project(self, bearings: Any) -> tuple[np.ndarray, np.ndarray]:
        """Project bearings (any length, OpenCV camera frame) to pixels.

        Returns:
            ``(pixels_xy [N, 2] float64, valid [N] bool)``; ``valid`` is False for rays
            outside the calibrated angular range. Pixels may lie outside the image.
        """

    @abc.abstractmethod
    def params(self) -> dict[str, Any]:
        """A JSON-serialisable description of the model (type and parameters)."""

    # Derived quantities ---------------------------------------------------------

    @property
    def height(self) -> int:
        return int(self.size_hw[0])

    @property
    def width(self) -> int:
        return int(self.size_hw[1])

    def fingerprint(self) -> str:
        """A stable hash of the model parameters, used as a cache key."""
        text = json.dumps(self.params(), sort_keys=True, default=float)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def incidence(self, pixels_xy: Any) -> np.ndarray:
        """Incidence angle (radians from the optical axis) of each pixel's ray; NaN if invalid."""
        bearings, valid = self.unproject(pixels_xy)
        ang = np.arccos(np.clip(bearings[:, 2], -1.0, 1.0))
        ang[~valid] = np.nan
        return ang

    def pixel_grid(self) -> np.ndarray:
        """All pixel centres as ``[H*W, 2]`` (x, y), row-major."""
        ys, xs = np.mgrid[0 : self.height, 0 : self.width]
        return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)

    def valid_mask(self) -> np.ndarray:
        """``[H, W]`` bool: pixels whose ray lies inside the calibrated range."""
        _, valid = self.unproject(self.pixel_grid())
        return valid.reshape(self.size_hw)

    def incidence_map(self) -> np.ndarray:
        """``[H, W]`` float64 incidence of every pixel (NaN outside the valid range)."""
        return self.incidence(self.pixel_grid()).reshape(self.size_hw)

    def radial_f(self, rho: Any) -> np.ndarray:
        """The lens's radial profile f(rho): ray (rho, f) in the (radial, axial) plane.

        For OCamCalib this is the direct polynomial itself; for other models it is the
        equivalent ``-rho / tan(incidence)``, measured along the image's +x direction from
        the principal point. Used by the ``"lens"`` ring, ``r = rc + k |f(rho+3) - f(rho)|``.
        """
        rho = np.atleast_1d(np.asarray(rho, dtype=np.float64))
        cx, cy = self.principal_point_xy
        pts = np.stack([cx + rho, np.full_like(rho, cy)], axis=1)
        bearings, _ = self.unproject(pts)
        radial = np.hypot(bearings[:, 0], bearings[:, 1])
        # Scale the bearing so that its radial component equals rho; f is its axial part.
        with np.errstate(divide="ignore", invalid="ignore"):
            f = -bearings[:, 2] * rho / radial
        f[rho == 0] = -self.focal_px
        return f

    def __repr__(self) -> str:
        p = self.params()
        kind = p.get("type", type(self).__name__)
        return f"<{type(self).__name__} {kind} {self.width}x{self.height}>"
