"""Radial-tangential distortion and the pinhole camera that uses it.

The radial-tangential ("radtan", Brown-Conrady, OpenCV ``plumb_bob``) distortion here is
used by the pinhole and the unified (cv2.omnidir) models. The camera matrix K they share
with the other parametric models is :class:`~spherefast_warp.camera.base.KMatrixModel`.

References:
    D. C. Brown, "Decentering Distortion of Lenses", Photogrammetric Engineering 1966;
    OpenCV ``cv::projectPoints`` (k1, k2, p1, p2, k3).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import (
    INVERSE_TOLERANCE,
    KMatrixModel,
    as_coefficients,
    check_coverage,
    check_finite,
    smallest_positive_root,
)

# Radial-tangential distortion ---------------------------------------------------------


def check_radtan(coeffs: Any) -> np.ndarray:
    """``(k1, k2, p1, p2[, k3])`` as float64 ``[5]``, or raise ``CalibrationError``."""
    d = as_coefficients("radtan distortion (k1, k2, p1, p2[, k3])", coeffs, (0, 4, 5))
    d = np.concatenate([d, np.zeros(5 - d.size)])
    for name, v in zip(("k1", "k2", "p1", "p2", "k3"), d):
        check_finite(name, v, -1e3, 1e3)
    return d


def radtan_distort(m: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Apply ``(k1, k2, p1, p2, k3)`` to undistorted normalised points ``[N, 2]``."""
    xd, yd = _distort_xy(m[:, 0], m[:, 1], d)
    return np.stack([xd, yd], axis=1)


def _distort_xy(x: np.ndarray, y: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy2 = 2.0 * x * y
    return x * radial + p1 * xy2 + p2 * (r2 + 2.0 * x * x), y * radial + p1 * (
        r2 + 2.0 * y * y
    ) + p2 * xy2


def _jacobian_xy(
    x: np.ndarray, y: np.ndarray, d: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The symmetric Jacobian of :func:`_distort_xy`: (dxd/dx, dxd/dy = dyd/dx, dyd/dy)."""
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))  # d radial / d r2, doubled
    j00 = radial + x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
    j01 = x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
    j11 = radial + y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
    return j00, j01, j11


def radtan_monotonic_radius(d: np.ndarray) -> float:
    """Undistorted radius where ``r (1 + k1 r^2 + k2 r^4 + k3 r^6)`` stops increasing."""
    k1, k2, _, _, k3 = d
    s = smallest_positive_root([1.0, 3.0 * k1, 5.0 * k2, 7.0 * k3])
    return float(np.sqrt(s))


def radtan_undistort(md: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Invert :func:`radtan_distort` by Newton in float64.

    Starts from the inverse of the radial part (tabulated up to the radius where it stops
    being monotonic), then refines with the full 2x2 Jacobian until every point converged.

    Returns:
        ``(m [N, 2], ok [N])``: ``ok`` where Newton converged inside the monotonic radius
        to a point whose Jacobian is not folded.
    """
    if not np.any(d):
        return md.copy(), np.ones(md.shape[0], dtype=bool)
    k1, k2, _, _, k3 = d
    r_mono = radtan_monotonic_radius(d)
    r_tab = np.linspace(0.0, min(r_mono, 1e3), 4097)
    rd_tab = r_tab * (1.0 + r_tab**2 * (k1 + r_tab**2 * (k2 + r_tab**2 * k3)))
    xd, yd = md[:, 0], md[:, 1]
    rd = np.hypot(xd, yd)
    scale = np.where(rd > 0, np.interp(rd, rd_tab, r_tab) / np.where(rd > 0, rd, 1.0), 1.0)
    x, y = xd * scale, yd * scale
    tol = INVERSE_TOLERANCE * (1.0 + rd)
    active = np.arange(x.size)
    for _ in range(20):  # Newton on the points not yet converged
        xa, ya = x[active], y[active]
        ex, ey = _distort_xy(xa, ya, d)
        ex -= xd[active]
        ey -= yd[active]
        todo = ((np.abs(ex) > tol[active]) | (np.abs(ey) > tol[active])) & np.isfinite(ex + ey)
        if not todo.any():
            break
        active, xa, ya, ex, ey = active[todo], xa[todo], ya[todo], ex[todo], ey[todo]
        j00, j01, j11 = _jacobian_xy(xa, ya, d)
        det = j00 * j11 - j01 * j01
        det = np.where(np.abs(det) > 1e-300, det, 1.0)
        x[active] = xa - (j11 * ex - j01 * ey) / det
        y[active] = ya - (j00 * ey - j01 * ex) / det
    ex, ey = _distort_xy(x, y, d)
    j00, j01, j11 = _jacobian_xy(x, y, d)
    ok = (np.abs(ex - xd) <= tol) & (np.abs(ey - yd) <= tol) & (j00 * j11 - j01 * j01 > 0)
    ok &= np.hypot(x, y) <= r_mono
    return np.stack([x, y], axis=1), ok


class PinholeRadtanModel(KMatrixModel):
    """Pinhole camera with radial-tangential distortion (OpenCV plumb_bob, Kalibr radtan).

    ``m = radtan(x / z, y / z)``, pixel ``= K m``; only rays in front of the camera
    (incidence < 90 degrees) and inside the radius where the radial distortion is
    monotonic are valid.

    Args:
        fx, fy, cx, cy: camera matrix, pixels; the ranges of :class:`~.base.KMatrixModel`
            (focal lengths 1e-3 .. 1e3 x the image diagonal, principal point in
            [-w, 2w] x [-h, 2h]).
        dist: ``(k1, k2, p1, p2[, k3])``, OpenCV order (Kalibr's ``r1, r2`` are p1, p2),
            each in [-1000, 1000].
        size_hw: image (height, width), integers in 1..65535.
        skew: ``K[0, 1]``, pixels.

    Raises:
        CalibrationError: a non-finite or out-of-range parameter (named, with its range),
            or a field of view that reaches no pixel of the image.

    Example:
        >>> cam = PinholeRadtanModel(400.0, 400.0, 319.5, 239.5, (0.0,) * 4, (480, 640))
        >>> px, ok = cam.project([[0.0, 0.0, 1.0]])
        >>> px.tolist(), ok.tolist()
        ([[319.5, 239.5]], [True])
    """

    model_type = "pinhole_radtan"

    def __init__(
        self,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        dist: Any,
        size_hw: tuple[int, int],
        skew: float = 0.0,
    ) -> None:
        super().__init__(fx, fy, cx, cy, size_hw, skew)
        self.dist = check_radtan(dist)
        self._r_mono = radtan_monotonic_radius(self.dist)
        check_coverage(self)

    def _lift(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mu, ok = radtan_undistort(m, self.dist)
        ray = np.concatenate([mu, np.ones((mu.shape[0], 1))], axis=1)
        return ray / np.linalg.norm(ray, axis=1, keepdims=True), ok

    def _project_unit(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ok = b[:, 2] > 0
        z = np.where(ok, b[:, 2], 1.0)
        mu = b[:, :2] / z[:, None]
        ok &= np.hypot(mu[:, 0], mu[:, 1]) <= self._r_mono
        return radtan_distort(mu, self.dist), ok

    def _incidence_limit(self) -> float:
        return float(min(np.arctan(self._r_mono), np.pi / 2 - 1e-9))

    def _axis_gain(self) -> float:
        return 1.0

    def _lens_params(self) -> dict[str, Any]:
        return {"dist": self.dist.tolist()}
