"""The Kannala-Brandt fisheye model (OpenCV cv2.fisheye, Kalibr pinhole-equi, Basalt kb4).

``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`` with
``theta = atan2(|(x, y)|, z)`` the incidence, ``m = theta_d (x, y) / |(x, y)|`` and
pixel ``= K m``. Unlike ``cv2.fisheye`` (which uses ``atan(r / z)``) the incidence comes
from ``atan2``, so lenses wider than 180 degrees work.

References:
    J. Kannala, S. S. Brandt, "A Generic Camera Model and Calibration Method for
    Conventional, Wide-Angle, and Fish-Eye Lenses", IEEE TPAMI 28(8), 2006;
    OpenCV ``cv::fisheye::projectPoints``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import CalibrationError
from .base import (
    INVERSE_TOLERANCE,
    KMatrixModel,
    check_coverage,
    check_finite,
    smallest_positive_root,
)


class KannalaBrandtModel(KMatrixModel):
    """Kannala-Brandt (equidistant + odd polynomial) fisheye, four coefficients.

    The model is valid up to the first incidence where ``theta_d(theta)`` stops
    increasing (never beyond 180 degrees), cut to the incidence of the image border (or
    to ``max_incidence_deg`` when given: calibration files do not store the range the
    polynomial was fitted over, and polynomials extrapolate badly).

    Args:
        fx, fy, cx, cy: camera matrix, pixels (fx, fy = pixels per radian at the axis);
            the ranges of :class:`~.base.KMatrixModel` (focal lengths 1e-3 .. 1e3 x the
            image diagonal, principal point in [-w, 2w] x [-h, 2h]).
        k: ``(k1, k2, k3, k4)``, dimensionless (per radian^2, ^4, ^6, ^8), each in
            [-100, 100]; ``theta_d`` must increase up to at least 10 degrees.
        size_hw: image (height, width), integers in 1..65535.
        skew: ``K[0, 1]`` in pixels (cv2.fisheye's ``alpha`` is ``skew / fx``).
        max_incidence_deg: optional upper bound of the valid incidence, degrees, in
            [1, 180].

    Raises:
        CalibrationError: a non-finite or out-of-range parameter (named, with its range),
            a polynomial that is not increasing near the axis, or a field of view that
            reaches no pixel of the image.

    Example:
        >>> cam = KannalaBrandtModel(200.0, 200.0, 319.5, 239.5, (0.0,) * 4, (480, 640))
        >>> px, ok = cam.project([[1.0, 0.0, 0.0]])  # 90 degrees off the axis
        >>> px.round(4).tolist(), ok.tolist()
        ([[633.6593, 239.5]], [True])
    """

    model_type = "kannala_brandt"

    def __init__(
        self,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        k: Any,
        size_hw: tuple[int, int],
        skew: float = 0.0,
        max_incidence_deg: float | None = None,
    ) -> None:
        super().__init__(fx, fy, cx, cy, size_hw, skew)
        coeffs = np.asarray(k, dtype=np.float64).ravel()
        if coeffs.size != 4:
            raise CalibrationError(f"Kannala-Brandt needs 4 coefficients k1..k4, got {coeffs.size}")
        self.k = np.array([check_finite(f"k{i + 1}", v, -1e2, 1e2) for i, v in enumerate(coeffs)])
        k1, k2, k3, k4 = self.k
        # d theta_d / d theta = 1 + 3 k1 t^2 + 5 k2 t^4 + 7 k3 t^6 + 9 k4 t^8, in s = t^2.
        mono = np.sqrt(smallest_positive_root([1.0, 3 * k1, 5 * k2, 7 * k3, 9 * k4]))
        self.theta_mono = float(min(mono, np.pi))
        if self.theta_mono < np.deg2rad(10.0):
            raise CalibrationError(
                f"theta_d(theta) stops increasing at {np.rad2deg(self.theta_mono):.2f} degrees:"
                f" not a real lens (k = {self.k.tolist()})"
            )
        self.max_incidence_deg = (
            None
            if max_incidence_deg is None
            else check_finite("max_incidence_deg", max_incidence_deg, 1.0, 180.0, note="degrees")
        )
        theta = np.linspace(0.0, self.theta_mono, 4097)
        self._theta_tab, self._theta_d_tab = theta, self.theta_d(theta)
        check_coverage(self)

    def theta_d(self, theta: np.ndarray) -> np.ndarray:
        """The distorted angle ``theta (1 + k1 theta^2 + ...)``, radians (float64)."""
        k1, k2, k3, k4 = self.k
        t2 = np.asarray(theta, dtype=np.float64) ** 2
        return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def _theta_d_prime(self, theta: np.ndarray) -> np.ndarray:
        k1, k2, k3, k4 = self.k
        t2 = theta * theta
        return 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))

    def solve_theta(self, theta_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Invert :meth:`theta_d` on its monotonic range by Newton in float64.

        Returns:
            ``(theta [N], ok [N])``; ``ok`` is False beyond the monotonic range or where
            Newton did not converge.
        """
        td = np.asarray(theta_d, dtype=np.float64)
        theta = np.interp(td, self._theta_d_tab, self._theta_tab)
        for _ in range(8):
            g = self.theta_d(theta) - td
            dg = self._theta_d_prime(theta)
            theta = theta - g / np.where(np.abs(dg) > 1e-12, dg, 1e-12)
            theta = np.clip(theta, 0.0, self.theta_mono)
        ok = (td <= self._theta_d_tab[-1]) & (
            np.abs(self.theta_d(theta) - td) <= INVERSE_TOLERANCE * (1.0 + td)
        )
        return theta, ok

    def _lift(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        td = np.hypot(m[:, 0], m[:, 1])
        theta, ok = self.solve_theta(td)
        s = np.where(td > 0, np.sin(theta) / np.where(td > 0, td, 1.0), 1.0)
        bearings = np.stack([m[:, 0] * s, m[:, 1] * s, np.cos(theta)], axis=1)
        return bearings, ok

    def _project_unit(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = np.hypot(b[:, 0], b[:, 1])
        theta = np.arctan2(r, b[:, 2])
        s = np.where(r > 0, self.theta_d(theta) / np.where(r > 0, r, 1.0), 1.0)
        return b[:, :2] * s[:, None], theta <= self.theta_mono

    def _incidence_limit(self) -> float:
        limit = self.theta_mono
        if self.max_incidence_deg is not None:
            limit = min(limit, float(np.deg2rad(self.max_incidence_deg)))
        # A ray at exactly 180 degrees has no azimuth: it cannot be projected.
        return float(min(limit, np.pi * (1.0 - 1e-9)))

    def _axis_gain(self) -> float:
        return 1.0

    def _lens_params(self) -> dict[str, Any]:
        return {"k": self.k.tolist(), "max_incidence_deg": self.max_incidence_deg}
