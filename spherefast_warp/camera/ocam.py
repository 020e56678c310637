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
from .base import (
    FOCAL_PER_DIAGONAL,
    CameraModel,
    as_coefficients,
    as_points,
    check_coverage,
    check_finite,
    check_principal_point,
    check_size_hw,
)

#: Largest acceptable error (pixels) of a file's inverse polynomial before it is refitted.
INVPOL_TOLERANCE_PX = 0.05
#: The toolbox's own target for a fitted inverse polynomial (findinvpoly.m).
INVPOL_FIT_TARGET_PX = 0.01
#: Most coefficients of either polynomial (the toolbox fits 4-5 direct, up to ~30 inverse).
MAX_TERMS = 64
#: Bound of each direct-polynomial term at the image diagonal D, ``|a_k| D^k <= B D`` for
#: k >= 1; real calibrations reach 84, so a bound of 1e6 only refuses absurd numbers, and
#: keeps ``pol(rho)`` far from float64 overflow over any radius of the image.
TERM_BOUND = 1e6


def _polyval(coeffs: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Horner evaluation of ascending coefficients, float64."""
    out = np.zeros_like(x, dtype=np.float64)
    for c in coeffs[::-1]:
        out = out * x + c
    return out


class OCamModel(CameraModel):
    """OCamCalib camera: ``z = pol(rho)`` with ``rho`` the distance from the centre.

    Args:
        pol: direct polynomial coefficients a0..aN, ascending (``ocam_model.ss``), 2..64
            of them: ``a0 < 0`` with ``|a0|`` (pixels per radian at the axis) in 1e-3 .. 1e3
            times the image diagonal D, and each later term bounded at D,
            ``|a_k| D^k <= 1e6 D``.
        center_rc: ``(xc, yc)`` = (row, column) of the centre, 0-based, pixels; in
            ``[-h, 2h] x [-w, 2w]``.
        affine: ``(c, d, e)`` of the stretch matrix ``[[c, d], [e, 1]]``:
            ``|c - 1|, |d|, |e| <= 0.5`` (real ones are within 0.02 of identity).
        size_hw: image ``(height, width)``, integers in 1..65535.
        invpol: inverse polynomial p0..pM, ascending (``ocam_model.invpol``), 1..64 finite
            coefficients; fitted as the toolbox's ``findinvpoly`` does when None, refitted
            (with a :class:`CalibrationWarning`) when it is more than 0.05 px wrong.

    Raises:
        CalibrationError: a non-finite or out-of-range parameter (the message names it,
            its value and the range), a polynomial that is not monotonic near the
            centre, or a field of view that reaches no pixel of the image.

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
        self.size_hw = check_size_hw(size_hw)
        h, w = self.size_hw
        pol = _check_pol(pol, float(np.hypot(h, w)))
        center = as_coefficients("center_rc", center_rc, range(2, 3))
        col, row = check_principal_point(
            "center_rc[1] (yc, the column)",
            center[1],
            "center_rc[0] (xc, the row)",
            center[0],
            self.size_hw,
        )
        aff = as_coefficients("affine (c, d, e)", affine, range(3, 4))
        note = "far from identity is not a lens: real ones are within 0.02 of it"
        c = check_finite("affine c", aff[0], 0.5, 1.5, note=note)
        d = check_finite("affine d", aff[1], -0.5, 0.5, note=note)
        e = check_finite("affine e", aff[2], -0.5, 0.5, note=note)
        self.pol = pol
        self.center_rc = (row, col)
        self.affine = (c, d, e)
        self._ainv = np.linalg.inv(np.array([[c, d], [e, 1.0]]))
        self._dpol = np.array([k * pol[k] for k in range(1, pol.size)], dtype=np.float64)
        self._setup_range()
        check_coverage(self)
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
        try:
            return cls(
                pol,
                (center[0], center[1]),
                (aff[0], aff[1], aff[2]),
                (int(size[0]), int(size[1])),
                invpol=invpol,
            )
        except CalibrationError as exc:  # a parameter out of range: name the file too
            raise CalibrationError(f"{source}: {exc}") from exc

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
        with np.errstate(over="ignore", invalid="ignore"):
            err = np.abs(_polyval(np.asarray(invpol, float), theta) - self._solve_rho(theta))
        return float(np.max(err))

    def _check_invpol(self, invpol: Any) -> np.ndarray:
        if invpol is None:
            self.invpol_source = "fitted"
            fitted = self.fit_invpol()
            self.invpol_error_px = self.invpol_error(fitted)
            return fitted
        arr = as_coefficients("invpol (the inverse polynomial)", invpol, range(1, MAX_TERMS + 1))
        if not np.all(np.isfinite(arr)):
            raise CalibrationError("invpol (the inverse polynomial) has non-finite coefficients")
        err = self.invpol_error(arr)
        if not err <= INVPOL_TOLERANCE_PX:  # NaN (an overflowing polynomial) too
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

    def _scaled(self, factor: float, size_hw: tuple[int, int]) -> OCamModel:
        # rho' = factor rho: the ray (u', v', factor pol(rho' / factor)), so a_k' =
        # a_k factor^(1 - k); rho' = factor invpol(theta); the affine has no unit.
        k = np.arange(self.pol.size)
        pol = self.pol * factor ** (1.0 - k)
        row, col = ((c + 0.5) * factor - 0.5 for c in self.center_rc)
        return OCamModel(pol, (row, col), self.affine, size_hw, invpol=self.invpol * factor)

    def params(self) -> dict[str, Any]:
        return {
            "type": "ocamcalib",
            "pol": self.pol.tolist(),
            "invpol": self.invpol.tolist(),
            "center_rc": list(self.center_rc),
            "affine": list(self.affine),
            "size_hw": list(self.size_hw),
        }


def _check_pol(pol: Any, diag: float) -> np.ndarray:
    """The direct polynomial, checked term by term against the image diagonal ``diag``."""
    pol = as_coefficients("pol (the direct polynomial a0..aN)", pol, range(2, MAX_TERMS + 1))
    if np.isfinite(pol[0]) and pol[0] >= 0:
        raise CalibrationError(
            f"a0 must be negative (the toolbox puts the scene at -z), got {pol[0]}"
        )
    lo, hi = FOCAL_PER_DIAGONAL
    note = f"px: -a0 is {lo:g} .. {hi:g} x the image diagonal of {diag:.0f} px"
    check_finite("a0", pol[0], -hi * diag, -lo * diag, note=note)
    for k in range(1, pol.size):
        bound = TERM_BOUND * diag ** (1 - k)
        note = f"|a{k}| D^{k} <= {TERM_BOUND:g} D, D = {diag:.0f} px the image diagonal"
        check_finite(f"a{k}", pol[k], -bound, bound, note=note)
    return pol
