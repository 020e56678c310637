"""The ideal equidistant fisheye (r = f * theta), with a closed form both ways.

It is the lens of the built-in demo and of the synthetic evaluation scenes (the 2010
report's 90, 150 and 190-degree lenses), and the model whose exact answers test the
numerical OCamCalib code.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import CalibrationError
from .base import (
    CameraModel,
    as_coefficients,
    as_points,
    check_coverage,
    check_finite,
    check_focal,
    check_principal_point,
    check_size_hw,
)

#: Accepted full field of view, degrees: below 1 degree a "fisheye" is a telescope; at
#: 360 the ray opposite the axis would have no azimuth.
FOV_RANGE_DEG = (1.0, 360.0)


class EquidistantModel(CameraModel):
    """Ideal equidistant fisheye: image radius ``r = f * theta`` (theta = incidence).

    Args:
        f: focal length in pixels per radian, 1e-3 .. 1e3 times the image diagonal.
        center_xy: principal point (x = column, y = row), pixels, in [-w, 2w] x [-h, 2h].
        size_hw: image (height, width), integers in 1..65535.
        fov_deg: full field of view in degrees, in [1, 360); rays beyond half of it are
            invalid.

    Raises:
        CalibrationError: a parameter that is not finite or outside its range (the
            message names it, its value and the range), or a field of view that
            reaches no pixel of the image.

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
        self.size_hw = check_size_hw(size_hw)
        self.fov_deg = _check_fov(fov_deg)
        self.f = check_focal("f", f, self.size_hw)
        cx, cy = as_coefficients("center_xy", center_xy, range(2, 3))
        self.center_xy = check_principal_point("center_xy[0]", cx, "center_xy[1]", cy, self.size_hw)
        check_coverage(self)

    @classmethod
    def from_fov(
        cls, fov_deg: float, size_hw: tuple[int, int], margin_px: float = 8.0
    ) -> EquidistantModel:
        """An image circle of the given field of view inscribed in the image (minus a margin).

        Raises:
            CalibrationError: a bad field of view or size, or a margin that leaves no
                image circle.
        """
        h, w = check_size_hw(size_hw)
        fov = _check_fov(fov_deg)
        margin = check_finite("margin_px", margin_px)
        radius = min(h, w) / 2.0 - margin
        if radius <= 0:
            raise CalibrationError(
                f"margin_px = {margin:g} leaves no image circle in a {w}x{h} image "
                f"(it must be below {min(h, w) / 2.0:g} px)"
            )
        f = radius / np.deg2rad(fov / 2.0)
        return cls(f, ((w - 1) / 2.0, (h - 1) / 2.0), (h, w), fov)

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

    def _scaled(self, factor: float, size_hw: tuple[int, int]) -> EquidistantModel:
        cx, cy = ((c + 0.5) * factor - 0.5 for c in self.center_xy)
        return EquidistantModel(self.f * factor, (cx, cy), size_hw, self.fov_deg)

    def params(self) -> dict[str, Any]:
        return {
            "type": "equidistant",
            "f": self.f,
            "center_xy": list(self.center_xy),
            "size_hw": list(self.size_hw),
            "fov_deg": self.fov_deg,
        }


def _check_fov(fov_deg: Any) -> float:
    lo, hi = FOV_RANGE_DEG
    return check_finite("fov_deg", fov_deg, lo, hi, open_high=True, note="degrees")
