"""The ideal equidistant fisheye (r = f * theta), with a closed form both ways.

It is the lens of the built-in demo and of the synthetic evaluation scenes (the 2010
report's 90, 150 and 190-degree lenses), and the model whose exact answers test the
numerical OCamCalib code.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import CalibrationError
from .base import CameraModel, as_points


class EquidistantModel(CameraModel):
    """Ideal equidistant fisheye: image radius ``r = f * theta`` (theta = incidence).

    Args:
        f: focal length in pixels per radian.
        center_xy: principal point (x = column, y = row), pixels.
        size_hw: image (height, width).
        fov_deg: full field of view in degrees; rays beyond half of it are invalid.

    Example:
        >>> cam = EquidistantModel.from_fov(190.0, size_hw=(480, 480))
        >>> px, ok = cam.project([[0.0, 0.0, 1.0]])
        >>> px.round(3).tolist(), ok.tolist()
        ([[239.5, 239.5]], [True])
    """

    def __init__(
        self,
        f: float,
        center_xy: tuple[float, float],
        size_hw: tuple[int, int],
        fov_deg: float,
    ) -> None:
        if not (np.isfinite(f) and f > 0):
            raise CalibrationError(f"focal length must be a positive finite number, got {f}")
        if not (0 < fov_deg < 360):
            raise CalibrationError(f"fov_deg must be in (0, 360), got {fov_deg}")
        h, w = (int(v) for v in size_hw)
        if h <= 0 or w <= 0:
            raise CalibrationError(f"size_hw must be positive, got {size_hw}")
        self.f = float(f)
        self.center_xy = (float(center_xy[0]), float(center_xy[1]))
        self.size_hw = (h, w)
        self.fov_deg = float(fov_deg)

    @classmethod
    def from_fov(
        cls, fov_deg: float, size_hw: tuple[int, int], margin_px: float = 8.0
    ) -> EquidistantModel:
        """An image circle of the given field of view inscribed in the image (minus a margin)."""
        h, w = size_hw
        radius = min(h, w) / 2.0 - margin_px
        f = radius / np.deg2rad(fov_deg / 2.0)
        return cls(f, ((w - 1) / 2.0, (h - 1) / 2.0), size_hw, fov_deg)

    @property
    def principal_point_xy(self) -> tuple[float, float]:
        return self.center_xy

    @property
    def focal_px(self) -> float:
        return self.f

    @property
    def max_incidence(self) -> float:
        return float(np.deg2rad(self.fov_deg / 2.0))

    def unproject(self, pixels_xy: Any) -> tuple[np.ndarray, np.ndarray]:
        p = as_points(pixels_xy, 2, "pixels_xy")
        dx = p[:, 0] - self.center_xy[0]
        dy = p[:, 1] - self.center_xy[1]
        r = np.hypot(dx, dy)
        theta = r / self.f
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(r > 0, np.sin(theta) / np.where(r > 0, r, 1.0), 0.0)
        bearings = np.stack([dx * s, dy * s, np.cos(theta)], axis=1)
        valid = theta <= self.max_incidence + 1e-12
        return bearings, valid

    def project(self, bearings: Any) -> tuple[np.ndarray, np.ndarray]:
        b = as_points(bearings, 3, "bearings")
        radial = np.hypot(b[:, 0], b[:, 1])
        theta = np.arctan2(radial, b[:, 2])
        r = self.f * theta
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(radial > 0, r / np.where(radial > 0, radial, 1.0), 0.0)
        pixels = np.stack(
            [self.center_xy[0] + b[:, 0] * s, self.center_xy[1] + b[:, 1] * s], axis=1
        )
        valid = theta <= self.max_incidence + 1e-12
        return pixels, valid

    def params(self) -> dict[str, Any]:
        return {
            "type": "equidistant",
            "f": self.f,
            "center_xy": list(self.center_xy),
            "size_hw": list(self.size_hw),
            "fov_deg": self.fov_deg,
        }
