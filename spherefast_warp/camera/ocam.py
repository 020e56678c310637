"""Scaramuzza's OCamCalib omnidirectional camera model (Taylor polynomial).

References:
    D. Scaramuzza, A. Martinelli, R. Siegwart, "A Toolbox for Easily Calibrating
    Omnidirectional Cameras", IROS 2006; the OCamCalib toolbox's ``cam2world`` /
    ``world2cam`` C functions and ``findinvpoly.m``.

Conventions (as the toolbox writes ``calib_results.txt``):

* the centre ``(xc, yc)`` is 0-based and **xc is the row, yc the column**;
* the affine ``[[c, d], [e, 1]]`` acts on ``(row - xc, col - yc)``;
* the toolbox frame has the scene at -z (``a0 < 0``); bearings returned here are in the
  OpenCV camera frame, ``(X, Y, Z)_cv = (y, x, -z)_toolbox``.

All polynomial evaluation is float64 on the host: long inverse polynomials printed with
six decimals are wrong by pixels in float32.
"""

from __future__ import annotations

import math
import os
import warnings
from typing import Any

import numpy as np

from ..errors import CalibrationError, CalibrationWarning
from .base import CameraModel, as_points

#: Largest acceptable error (pixels) of a file's inverse polynomial before it is refitted.
INVPOL_TOLERANCE_PX = 0.05
#: The toolbox's own target for a fitted inverse polynomial (findinvpoly.m).
INVPOL_FIT_TARGET_PX = 0.01


def _polyval(coeffs: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Horner evaluation of ascending coefficients, float64."""
    out = np.zeros_like(x, dtype=np.float64)
    for c in coeffs[::-1]:
        out = out * x + c
    return out


class OCamModel(CameraModel):
    """OCamCalib camera: ``z = pol(rho)`` with ``rho`` the distance from the centre.

    Args:
        pol: direct polynomial coefficients a0..aN, ascending (``ocam_model.ss``).
        center_rc: ``(xc, yc)`` = (row, column) of the centre, 0-based.
        affine: ``(c, d, e)`` of the stretch matrix ``[[c, d], [e, 1]]``.
        size_hw: image ``(height, width)``.
        invpol: inverse polynomial p0..pM, ascending (``ocam_model.invpol``); fitted as
            the toolbox's ``findinvpoly`` does when None, refitted (with a
            :class:`CalibrationWarning`) when it is more than 0.05 px wrong.

    Raises:
        CalibrationError: non-finite or absurd coefficients, a0 >= 0, a singular affine,
            or a size that is not positive.

    Example:
        >>> cam = OCamModel(pol=[-200.0, 0.0, 1e-3], center_rc=(239.5, 319.5),
        ...                 affine=(1.0, 0.0, 0.0), size_hw=(480, 640))
        >>> b, ok = cam.unproject([[319.5, 239.5]])
        >>> b.round(6).tolist(), ok.tolist()
        ([[0.0, 0.0, 1.0]], [True])
    """

    def __init__(
        self,
        pol: Any,
        center_rc: tuple[float, float],
        affine: tuple[float, float, float],
        size_hw: tuple[int, int],
        invpol: Any = None,
    ) -> None:
        pol = np.asarray(pol, dtype=np.float64).ravel()
        if pol.size < 2:
            raise CalibrationError(f"direct polynomial needs at least 2 terms, got {pol.size}")
        if not np.all(np.isfinite(pol)):
            raise CalibrationError("direct polynomial has non-finite coefficients")
        if not pol[0] < 0:
            raise CalibrationError(
                f"a0 must be negative (the toolbox puts the scene at -z), got {pol[0]}"
            )
        center = np.asarray(center_rc, dtype=np.float64).ravel()
        aff = np.asarray(affine, dtype=np.float64).ravel()
        if center.size != 2 or not np.all(np.isfinite(center)):
            raise CalibrationError(f"center_rc must be 2 finite numbers, got {center_rc}")
        if aff.size != 3 or not np.all(np.isfinite(aff)):
            raise CalibrationError(f"affine must be 3 finite numbers (c, d, e), got {affine}")
        try:
            h, w = (int(v) for v in size_hw)
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"size_hw must be two integers, got {size_hw}") from exc
        if h <= 0 or w <= 0 or h > 65535 or w > 65535:
            raise CalibrationError(f"image size must be in 1..65535, got {h}x{w} (h x w)")
        c, d, e = aff
        det = c - d * e
        if abs(det) < 1e-6:
            raise CalibrationError(f"affine [[c, d], [e, 1]] is singular (c={c}, d={d}, e={e})")
        if abs(c - 1) > 0.5 or abs(d) > 0.5 or abs(e) > 0.5:
            raise CalibrationError(
                f"affine (c={c}, d={d}, e={e}) is far from identity: not a real camera"
            )
        self.pol = pol
        self.center_rc = (float(center[0]), float(center[1]))
        self.affine = (float(c), float(d), float(e))
        self.size_hw = (h, w)
        self._ainv = np.linalg.inv(np.array([[c, d], [e, 1.0]]))
        self._dpol = np.array([k * pol[k] for k in range(1, pol.size)], dtype=np.float64)
        self._setup_range()
        self.invpol_source = "file"
        self.invpol_error_px = math.nan
        self.invpol = self._check_invpol(invpol)

    # Construction -----------------------------------------------------------------

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> OCamModel:
        """Read a ``calib_results.txt`` exactly as the OCamCalib toolbox writes it.

        Raises:
            CalibrationError: unreadable file, or a line that is not what the format
                expects there (the message names the line number).
        """
        try:
            with open(path, encoding="utf-8", errors="strict") as fh:
                text = fh.read(1 << 20)
        except (OSError, UnicodeDecodeError) as exc:
            raise CalibrationError(f"cannot read calibration file {path}: {exc}") from exc
        return cls.from_text(text, source=str(path))

    @classmethod
    def from_text(cls, text: str, source: str = "<text>") -> OCamModel:
        """Parse the text of a ``calib_results.txt`` (see :meth:`from_file`)."""
        rows: list[tuple[int, list[float]]] = []
        for lineno, raw in enumerate(text.splitlines(), start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            try:
                vals = [float(tok) for tok in line.split()]
            except ValueError as exc:
                raise CalibrationError(
                    f"{source}:{lineno}: expected numbers, got {line[:60]!r}"
                ) from exc
            rows.append((lineno, vals))
        expected = [
            ("the direct polynomial 'N a0 .. a(N-1)'", None),
            ("the inverse polynomial 'M p0 .. p(M-1)'", None),
            ("the centre 'xc yc' (row, column)", 2),
            ("the affine parameters 'c d e'", 3),
            ("the image size 'height width'", 2),
        ]
        parsed: list[list[float]] = []
        for index, (what, count) in enumerate(expected):
            if index >= len(rows):
                raise CalibrationError(
                    f"{source}: file ends after {len(rows)} data lines; expected {what} next"
                )
            lineno, vals = rows[index]
            if count is None:
                n = vals[0]
                if n != int(n) or n < 1 or len(vals) != int(n) + 1:
                    raise CalibrationError(
                        f"{source}:{lineno}: expected {what}: the count {vals[0]:g} does not "
                        f"match the {len(vals) - 1} coefficients that follow"
                    )
                vals = vals[1:]
            elif len(vals) != count:
                raise CalibrationError(
                    f"{source}:{lineno}: expected {what} ({count} numbers), got {len(vals)}"
                )
            if not all(math.isfinite(v) for v in vals):
                raise CalibrationError(f"{source}:{lineno}: {what} has non-finite values")
            parsed.append(vals)
        if len(rows) > len(expected):
            lineno = rows[len(expected)][0]
            raise CalibrationError(f"{source}:{lineno}: unexpected data after the image size")
        pol, invpol, center, aff, size = parsed
        if any(v != int(v) for v in size):
            raise CalibrationError(f"{source}: image size must be integers, got {size}")
        return cls(
            pol,
            (center[0], center[1]),
            (aff[0], aff[1], aff[2]),
            (int(size[0]), int(size[1])),
            invpol=invpol,
        )

    @classmethod
    def from_matlab(
        cls,
        ss: Any,
        xc: float,
        yc: float,
        c: float,
        d: float,
        e: float,
        width: int,
        height: int,
    ) -> OCamModel:
        """From the toolbox's MATLAB ``ocam_model`` fields (1-based ``xc``, ``yc``)."""
        return cls(ss, (xc - 1.0, yc - 1.0), (c, d, e), (height, width))

    def to_text(self) -> str:
        """The model in the toolbox's ``calib_results.txt`` format (round-trips exactly)."""

        def fmt(vals: np.ndarray | tuple[float, ...]) -> str:
            return " ".join(repr(float(v)) for v in vals)

        return (
            "#polynomial coefficients for the DIRECT mapping function (ocam_model.ss in "
            "MATLAB). These are used by cam2world\n\n"
            f"{self.pol.size} {fmt(self.pol)}\n\n"
            "#polynomial coefficients for the inverse mapping function (ocam_model.invpol "
            "in MATLAB). These are used by world2cam\n\n"
            f"{self.invpol.size} {fmt(self.invpol)}\n\n"
            '#center: "row" and "column", starting from 0 (C convention)\n\n'
            f"{fmt(self.center_rc)}\n\n"
            '#affine parameters "c", "d", "e"\n\n'
            f"{fmt(self.affine)}\n\n"
            '#image size: "height" and "width"\n\n'
            f"{self.size_hw[0]} {self.size_hw[1]}\n"
        )

    # Valid range and the exact inverse ---------------------------------------------

    def _setup_range(self) -> None:
        h, w = self.size_hw
        corners = np.array([[0, 0], [0, w - 1], [h - 1, 0], [h - 1, w - 1]], dtype=np.float64)
        uv = (corners - np.array(self.center_rc)) @ self._ainv.T
        rho_img = float(np.max(np.hypot(uv[:, 0], uv[:, 1]))) + 2.0
        rho = np.linspace(0.0, rho_img, 8193)
        phi = np.arctan2(_polyval(self.pol, rho), rho)  # elevation, -pi/2 on the axis
        bad = np.nonzero(np.diff(phi) <= 0)[0]
        if bad.size and bad[0] < 8:
            raise CalibrationError(
                "the direct polynomial is not monotonic near the centre: not a valid lens"
            )
        last = int(bad[0]) if bad.size else rho.size - 1
        self.rho_max = float(rho[last])
        self.elevation_max = float(phi[last])
        # The inverse polynomial is judged (and fitted) where the toolbox fits it: inside
        # the circle inscribed in the image, where every real calibration has data.
        cy, cx = self.center_rc
        inscribed = min(cx, cy, w - 1 - cx, h - 1 - cy)
        self._rho_fit = float(min(self.rho_max, max(inscribed, 8.0)))
        self._rho_tab = rho[: last + 1]
        self._phi_tab = phi[: last + 1]

    def _solve_rho(self, theta: np.ndarray) -> np.ndarray:
        """Exact inverse: rho with atan2(pol(rho), rho) = theta, by Newton in float64."""
        th = np.clip(theta, self._phi_tab[0], self._phi_tab[-1] + 0.2)
        rho = np.interp(th, self._phi_tab, self._rho_tab)
        cs, sn = np.cos(theta), np.sin(theta)
        for _ in range(6):
            g = _polyval(self.pol, rho) * cs - rho * sn
            dg = _polyval(self._dpol, rho) * cs - sn
            step = np.where(np.abs(dg) > 1e-12, g / np.where(dg == 0, 1.0, dg), 0.0)
            rho = rho - step
        return rho

    def _theta_grid(self) -> np.ndarray:
        top = float(np.arctan2(_polyval(self.pol, np.array([self._rho_fit]))[0], self._rho_fit))
        return np.linspace(-np.pi / 2, top, 2000)

    def fit_invpol(self, max_error_px: float = INVPOL_FIT_TARGET_PX) -> np.ndarray:
        """Fit the inverse polynomial rho(theta) as ``findinvpoly.m`` does, in float64.

        The degree grows until the largest error over the valid range is below
        ``max_error_px``.
        """
        theta = self._theta_grid()
        rho = self._solve_rho(theta)
        best, best_err = np.array([self.rho_max]), math.inf
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", np.exceptions.RankWarning)
            for deg in range(2, 30):
                coeffs = np.polynomial.Polynomial.fit(theta, rho, deg).convert().coef
                err = float(np.max(np.abs(_polyval(coeffs, theta) - rho)))
                if err < best_err:
                    best, best_err = coeffs, err
                if err < max_error_px:
                    break
        return np.asarray(best, dtype=np.float64)

    def invpol_error(self, invpol: Any) -> float:
        """Largest error (pixels) of an inverse polynomial over the valid range."""
        theta = self._theta_grid()
        return float(
            np.max(np.abs(_polyval(np.asarray(invpol, float), theta) - self._solve_rho(theta)))
        )

    def _check_invpol(self, invpol: Any) -> np.ndarray:
        if invpol is None:
            self.invpol_source = "fitted"
            fitted = self.fit_invpol()
            self.invpol_error_px = self.invpol_error(fitted)
            return fitted
        arr = np.asarray(invpol, dtype=np.float64).ravel()
        if arr.size == 0 or not np.all(np.isfinite(arr)):
            raise CalibrationError("inverse polynomial is empty or has non-finite coefficients")
        err = self.invpol_error(arr)
        if err > INVPOL_TOLERANCE_PX:
            warnings.warn(
                f"the calibration's inverse polynomial is {err:.3f} px wrong "
                f"(tolerance {INVPOL_TOLERANCE_PX} px); refitting it from the direct "
                "polynomial (projection always solves the direct polynomial exactly)",
                CalibrationWarning,
                stacklevel=3,
            )
            self.invpol_source = "refitted"
            refit = self.fit_invpol()
            self.invpol_error_px = self.invpol_error(refit)
            self.file_invpol_error_px = err
            return refit
        self.invpol_error_px = err
        return arr

    # CameraModel interface -----------------------------------------------------------

    @property
    def principal_point_xy(self) -> tuple[float, float]:
        return (self.center_rc[1], self.center_rc[0])

    @property
    def focal_px(self) -> float:
        return float(abs(self.pol[0]))

    @property
    def max_incidence(self) -> float:
        return float(np.pi / 2 + self.elevation_max)

    def unproject(self, pixels_xy: Any) -> tuple[np.ndarray, np.ndarray]:
        """cam2world: pixels (x = column, y = row) -> unit bearings, OpenCV frame."""
        p = as_points(pixels_xy, 2, "pixels_xy")
        rc = np.stack([p[:, 1] - self.center_rc[0], p[:, 0] - self.center_rc[1]], axis=1)
        uv = rc @ self._ainv.T
        rho = np.hypot(uv[:, 0], uv[:, 1])
        z = _polyval(self.pol, rho)
        ray = np.stack([uv[:, 1], uv[:, 0], -z], axis=1)  # (y, x, -z) of the toolbox frame
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        valid = rho <= self.rho_max
        return ray, valid

    def project(self, bearings: Any) -> tuple[np.ndarray, np.ndarray]:
        """world2cam: bearings (OpenCV frame, any length) -> pixels, exact in float64."""
        b = as_points(bearings, 3, "bearings")
        x_t, y_t, z_t = b[:, 1], b[:, 0], -b[:, 2]
        norm = np.hypot(x_t, y_t)
        theta = np.arctan2(z_t, norm)
        rho = self._solve_rho(theta)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(norm > 0, rho / np.where(norm > 0, norm, 1.0), 0.0)
        u, v = x_t * s, y_t * s
        c, d, e = self.affine
        row = c * u + d * v + self.center_rc[0]
        col = e * u + v + self.center_rc[1]
        valid = (theta <= self.elevation_max + 1e-12) & np.isfinite(row) & np.isfinite(col)
        return np.stack([col, row], axis=1), valid

    def radial_f(self, rho: Any) -> np.ndarray:
        """The direct polynomial itself, f(rho) = pol(rho) (float64)."""
        return _polyval(self.pol, np.atleast_1d(np.asarray(rho, dtype=np.float64)))

    def params(self) -> dict[str, Any]:
        return {
            "type": "ocamcalib",
            "pol": self.pol.tolist(),
            "invpol": self.invpol.tolist(),
            "center_rc": list(self.center_rc),
            "affine": list(self.affine),
            "size_hw": list(self.size_hw),
        }
