"""Mei's unified omnidirectional model (cv2.omnidir, Kalibr omni-radtan, Basalt ucm).

A bearing is put on the unit sphere, seen from a centre ``xi`` behind the sphere's
centre, ``m_u = (x, y) / (z + xi)``, distorted by radtan (k1, k2, p1, p2) and mapped by
K: ``pixel = K radtan(m_u)``. The lift from the plane back to the sphere is closed form.

Validity (closed form): a unit bearing projects one-to-one when ``z > -w`` with
``w = xi`` for ``xi <= 1`` and ``w = 1 / xi`` for ``xi > 1`` (Usenko et al. 2018, UCM);
with distortion, only inside the radius where the radial distortion is monotonic.

References:
    C. Mei, P. Rives, "Single View Point Omnidirectional Camera Calibration from Planar
    Grids", ICRA 2007; C. Geyer, K. Daniilidis, "A Unifying Theory for Central Panoramic
    Systems", ECCV 2000; OpenCV contrib ``cv::omnidir::projectPoints``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import CalibrationError
from .base import KMatrixModel, check_coverage, check_finite
from .pinhole_radtan import (
    check_radtan,
    radtan_distort,
    radtan_monotonic_radius,
    radtan_undistort,
)


class UnifiedModel(KMatrixModel):
    """Unified (Mei) camera model with optional radial-tangential distortion.

    Args:
        fx, fy, cx, cy: camera matrix of the generalised projection, pixels; the ranges
            of :class:`~.base.KMatrixModel` (focal lengths 1e-3 .. 1e3 x the image
            diagonal, principal point in [-w, 2w] x [-h, 2h]).
        xi: mirror parameter, distance of the projection centre behind the sphere centre
            (0 is a pinhole, 1 a parabolic mirror), in [0, 10].
        size_hw: image (height, width), integers in 1..65535.
        dist: ``(k1, k2, p1, p2)`` radtan on the normalised plane, OpenCV order, each in
            [-1000, 1000].
        skew: ``K[0, 1]`` in pixels (cv2.omnidir's ``s``).

    Raises:
        CalibrationError: a non-finite or out-of-range parameter (named, with its range),
            or a field of view that reaches no pixel of the image.

    Example:
        >>> cam = UnifiedModel(300.0, 300.0, 319.5, 239.5, 1.0, (480, 640))
        >>> px, ok = cam.project([[1.0, 0.0, 0.0]])  # 90 degrees: m = x / (0 + 1)
        >>> px.tolist(), ok.tolist()
        ([[619.5, 239.5]], [True])
    """

    model_type = "unified"

    def __init__(
        self,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        xi: float,
        size_hw: tuple[int, int],
        dist: Any = (0.0, 0.0, 0.0, 0.0),
        skew: float = 0.0,
    ) -> None:
        super().__init__(fx, fy, cx, cy, size_hw, skew)
        self.xi = check_finite("xi", xi, 0.0, 10.0)
        d = check_radtan(dist)
        if d[4] != 0:
            raise CalibrationError("the unified model takes 4 distortion terms (k1, k2, p1, p2)")
        self.dist = d
        self._r_mono = radtan_monotonic_radius(d)
        check_coverage(self)

    @classmethod
    def from_ucm(
        cls,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        alpha: float,
        size_hw: tuple[int, int],
    ) -> UnifiedModel:
        """From Basalt's / Usenko's UCM parameters: ``m = (x, y) / (alpha d + (1 - alpha) z)``.

        The two are the same model with ``xi = alpha / (1 - alpha)`` and
        ``f_mei = f_ucm / (1 - alpha)``.
        """
        a = check_finite("alpha", alpha, 0.0, 1.0, open_high=True)
        g = 1.0 - a
        return cls(float(fx) / g, float(fy) / g, cx, cy, a / g, size_hw)

    @property
    def _w(self) -> float:
        return self.xi if self.xi <= 1.0 else 1.0 / self.xi

    def _lift(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mu, ok = radtan_undistort(m, self.dist)
        bearings, on_sphere = self._sphere_lift(mu)
        return bearings, ok & on_sphere

    def _sphere_lift(self, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mei's closed-form lift of undistorted normalised points to the unit sphere."""
        r2 = mu[:, 0] ** 2 + mu[:, 1] ** 2
        disc = 1.0 + (1.0 - self.xi**2) * r2
        factor = (self.xi + np.sqrt(np.maximum(disc, 0.0))) / (1.0 + r2)
        bearings = np.stack([factor * mu[:, 0], factor * mu[:, 1], factor - self.xi], axis=1)
        return bearings, (disc >= 0) & (bearings[:, 2] >= -self._w - 1e-12)

    def _project_unit(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ok = b[:, 2] > -self._w
        den = b[:, 2] + self.xi
        mu = b[:, :2] / np.where(den > 0, den, 1.0)[:, None]
        ok &= (den > 0) & (np.hypot(mu[:, 0], mu[:, 1]) <= self._r_mono)
        return radtan_distort(mu, self.dist), ok

    def _incidence_limit(self) -> float:
        limit = float(np.arccos(-self._w))
        if np.isfinite(self._r_mono):  # where the distortion folds, on the +x axis
            b, ok = self._sphere_lift(np.array([[self._r_mono, 0.0]]))
            if ok[0]:
                limit = min(limit, float(np.arctan2(b[0, 0], b[0, 2])))
        return limit

    def _axis_gain(self) -> float:
        return 1.0 / (1.0 + self.xi)

    def _lens_params(self) -> dict[str, Any]:
        return {"xi": self.xi, "dist": self.dist[:4].tolist()}
