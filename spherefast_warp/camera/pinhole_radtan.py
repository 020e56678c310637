"""The camera matrix K shared by the parametric models, radtan distortion, and the pinhole.

Every parametric lens model here (Kannala-Brandt, unified, double sphere, extended
unified, pinhole) maps a unit bearing to a point ``m`` of a normalised plane and then
applies the camera matrix ``K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]``. The common
part lives in :class:`KMatrixModel`: checks of K and the image size, the pixel <->
normalised maps, and the angular range (the model's closed-form limit, cut to the
incidence of the image border, the widest angle a calibration can have data for).

This module also holds the radial-tangential ("radtan", Brown-Conrady, OpenCV
``plumb_bob``) distortion used by the pinhole and the unified (cv2.omnidir) models.

References:
    D. C. Brown, "Decentering Distortion of Lenses", Photogrammetric Engineering 1966;
    OpenCV ``cv::projectPoints`` (k1, k2, p1, p2, k3).
"""

from __future__ import annotations

import abc
from typing import Any

import numpy as np

from ..errors import CalibrationError
from .base import CameraModel, as_points

#: Largest |normalised residual| accepted from an iterative inverse (about 1e-8 px).
INVERSE_TOLERANCE = 1e-11


def check_finite(name: str, value: Any, low: float = -np.inf, high: float = np.inf) -> float:
    """``value`` as a float in ``[low, high]``, or raise ``CalibrationError`` naming it."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{name} must be a number, got {value!r}") from exc
    if not np.isfinite(v):
        raise CalibrationError(f"{name} must be finite, got {v}")
    if not low <= v <= high:
        raise CalibrationError(f"{name} = {v} is outside the plausible range [{low}, {high}]")
    return v


def smallest_positive_root(coeffs_ascending: list[float]) -> float:
    """Smallest real root > 0 of a polynomial (ascending coefficients); inf if none."""
    c = np.trim_zeros(np.asarray(coeffs_ascending, dtype=np.float64), "b")
    if c.size < 2:
        return float("inf")
    roots = np.roots(c[::-1])
    real = roots[np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots.real))].real
    real = real[real > 0]
    return float(real.min()) if real.size else float("inf")


class KMatrixModel(CameraModel):
    """A central lens model followed by the camera matrix K (base of the parametric models).

    Subclasses implement the lens part in normalised coordinates: :meth:`_lift`,
    :meth:`_project_unit`, :meth:`_incidence_limit`, :meth:`_axis_gain` and
    :meth:`_lens_params`.

    Args:
        fx, fy: focal lengths, pixels (per unit of the normalised plane).
        cx, cy: principal point (x = column, y = row), pixels.
        size_hw: image (height, width) in pixels.
        skew: ``K[0, 1]`` in pixels (0 for nearly every camera).

    Raises:
        CalibrationError: non-finite or implausible K, or a bad image size.
    """

    model_type: str = "kmatrix"

    def __init__(
        self,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        size_hw: tuple[int, int],
        skew: float = 0.0,
    ) -> None:
        try:
            h, w = (int(v) for v in size_hw)
            exact = all(float(v) == int(v) for v in size_hw)
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"size_hw must be two integers, got {size_hw!r}") from exc
        if not exact or not (0 < h <= 65535 and 0 < w <= 65535):
            raise CalibrationError(f"image size must be integers in 1..65535, got {size_hw}")
        side = float(max(h, w))
        self.fx = check_finite("fx", fx, 1e-3 * side, 1e3 * side)
        self.fy = check_finite("fy", fy, 1e-3 * side, 1e3 * side)
        if not 0.2 <= self.fx / self.fy <= 5.0:
            raise CalibrationError(f"fx / fy = {self.fx / self.fy:.3f} is not a real camera")
        self.cx = check_finite("cx", cx, -w, 2.0 * w)
        self.cy = check_finite("cy", cy, -h, 2.0 * h)
        self.skew = check_finite("skew", skew, -0.5 * self.fx, 0.5 * self.fx)
        self.size_hw = (h, w)
        self._max_incidence: float | None = None

    # Lens hooks, in the normalised plane -------------------------------------------

    @abc.abstractmethod
    def _lift(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised points ``[N, 2]`` -> (unit bearings ``[N, 3]``, model-valid ``[N]``)."""

    @abc.abstractmethod
    def _project_unit(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit bearings ``[N, 3]`` -> (normalised points ``[N, 2]``, model-valid ``[N]``)."""

    @abc.abstractmethod
    def _incidence_limit(self) -> float:
        """The model's own largest valid incidence (radians), from its closed form."""

    @abc.abstractmethod
    def _axis_gain(self) -> float:
        """d|m|/d(incidence) at the optical axis (1 for KB, 1 / (1 + xi) for unified)."""

    @abc.abstractmethod
    def _lens_params(self) -> dict[str, Any]:
        """The lens parameters (everything but K and the size), JSON-serialisable."""

    # Shared maps ---------------------------------------------------------------------

    def _to_normalised(self, p: np.ndarray) -> np.ndarray:
        my = (p[:, 1] - self.cy) / self.fy
        mx = (p[:, 0] - self.cx - self.skew * my) / self.fx
        return np.stack([mx, my], axis=1)

    def _to_pixels(self, m: np.ndarray) -> np.ndarray:
        x = self.fx * m[:, 0] + self.skew * m[:, 1] + self.cx
        y = self.fy * m[:, 1] + self.cy
        return np.stack([x, y], axis=1)

    @property
    def principal_point_xy(self) -> tuple[float, float]:
        return (self.cx, self.cy)

    @property
    def focal_px(self) -> float:
        return float(np.sqrt(self.fx * self.fy) * self._axis_gain())

    @property
    def max_incidence(self) -> float:
        """The model's limit, cut to the widest incidence seen on the image border."""
        if self._max_incidence is None:
            limit = float(self._incidence_limit())
            h, w = self.size_hw
            n = max(h, w) + 1
            xs, ys = np.linspace(-0.5, w - 0.5, n), np.linspace(-0.5, h - 0.5, n)
            border = np.concatenate(
                [
                    np.stack([xs, np.full(n, -0.5)], 1),
                    np.stack([xs, np.full(n, h - 0.5)], 1),
                    np.stack([np.full(n, -0.5), ys], 1),
                    np.stack([np.full(n, w - 0.5), ys], 1),
                ]
            )
            b, ok = self._lift(self._to_normalised(border))
            theta = np.arctan2(np.hypot(b[:, 0], b[:, 1]), b[:, 2])
            ok &= np.isfinite(theta)
            self._max_incidence = limit if not ok.all() else min(limit, float(theta.max()))
        return self._max_incidence

    def unproject(self, pixels_xy: Any) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (x = column, y = row) -> unit bearings (OpenCV frame), validity mask."""
        p = as_points(pixels_xy, 2, "pixels_xy")
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            b, ok = self._lift(self._to_normalised(p))
            theta = np.arctan2(np.hypot(b[:, 0], b[:, 1]), b[:, 2])
        ok = ok & np.isfinite(theta) & (theta <= self.max_incidence + 1e-12)
        return b, ok

    def project(self, bearings: Any) -> tuple[np.ndarray, np.ndarray]:
        """Bearings (OpenCV frame, any length > 0) -> pixels (x, y), validity mask."""
        b = as_points(bearings, 3, "bearings")
        norm = np.linalg.norm(b, axis=1)
        good = np.isfinite(norm) & (norm > 0)
        unit = b / np.where(good, norm, 1.0)[:, None]
        unit[~good] = (0.0, 0.0, 1.0)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            m, ok = self._project_unit(unit)
            pixels = self._to_pixels(m)
        theta = np.arctan2(np.hypot(unit[:, 0], unit[:, 1]), unit[:, 2])
        ok = ok & good & (theta <= self.max_incidence + 1e-12) & np.isfinite(pixels).all(1)
        return pixels, ok

    def params(self) -> dict[str, Any]:
        return {
            "type": self.model_type,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "skew": self.skew,
            **self._lens_params(),
            "size_hw": list(self.size_hw),
        }


# Radial-tangential distortion ---------------------------------------------------------


def check_radtan(coeffs: Any) -> np.ndarray:
    """``(k1, k2, p1, p2[, k3])`` as float64 ``[5]``, or raise ``CalibrationError``."""
    d = np.asarray(coeffs, dtype=np.float64).ravel()
    if d.size not in (0, 4, 5):
        raise CalibrationError(
            f"radtan distortion needs 4 or 5 coefficients (k1, k2, p1, p2[, k3]), got {d.size}"
        )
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
        fx, fy, cx, cy: camera matrix, pixels.
        dist: ``(k1, k2, p1, p2[, k3])``, OpenCV order (Kalibr's ``r1, r2`` are p1, p2).
        size_hw: image (height, width).
        skew: ``K[0, 1]``, pixels.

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
