"""The camera-model interface every lens model implements, and the K-matrix base class.

The sampling-ring LUT needs only two maps from a model: pixel -> unit bearing
(:meth:`CameraModel.unproject`) and bearing -> pixel (:meth:`CameraModel.project`), each
with a validity mask. Everything else here is derived from those two.

Conventions shared by every model:

* pixels are ``pixels_xy[N, 2]`` with x = column, y = row, 0-based, and integer
  coordinates at pixel centres;
* bearings are unit vectors ``[N, 3]`` in the OpenCV camera frame: x right, y down,
  z forward along the optical axis;
* the incidence of a ray is its angle from the optical axis, in radians.

Every parametric lens model (Kannala-Brandt, unified, double sphere, extended unified,
pinhole) maps a unit bearing to a point ``m`` of a normalised plane and then applies the
camera matrix ``K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]``. The common part lives in
:class:`KMatrixModel`: checks of K and the image size, the pixel <-> normalised maps, and
the angular range (the model's closed-form limit, cut to the incidence of the image
border, the widest angle a calibration can have data for).

Every model validates its parameters when it is built (so every loader does too) with
the checks here: finite numbers in sane ranges, named in the error with their range, and
a field of view that reaches the image (:func:`check_coverage`).
"""

from __future__ import annotations

import abc
import hashlib
import json
from collections.abc import Sequence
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

    def scaled(self, factor: float) -> CameraModel:
        """The same camera seen through its image resized by ``factor`` (an image pyramid).

        The resized image is ``round(H * factor) x round(W * factor)`` pixels, as
        ``cv2.resize(image, None, fx=factor, fy=factor)`` makes it, and a pixel ``x`` of
        this model is ``(x + 0.5) * factor - 0.5`` there (pixel centres at integers, the
        image's outer edge fixed): the scaled model gives that pixel the same bearing.

        Args:
            factor: the resize factor, in (0, 16]; below 1 for a coarser level.

        Raises:
            CalibrationError: ``factor`` out of range, a model class that cannot be
                scaled, or a scaled image too small for the model's own checks.

        Example:
            >>> from spherefast_warp.camera import EquidistantModel
            >>> half = EquidistantModel.from_fov(190.0, size_hw=(480, 640)).scaled(0.5)
            >>> half.size_hw, half.center_xy
            ((240, 320), (159.5, 119.5))
        """
        f = check_finite("factor", factor, 1e-6, 16.0, note="the resize factor")
        h, w = self.size_hw
        size = (int(np.rint(h * f)), int(np.rint(w * f)))
        if min(size) < 1:
            raise CalibrationError(f"factor {f:g} leaves no pixel of the {w}x{h} image")
        return self._scaled(f, size)

    def _scaled(self, factor: float, size_hw: tuple[int, int]) -> CameraModel:
        """:meth:`scaled` of this class (``size_hw`` already computed)."""
        raise CalibrationError(f"{type(self).__name__} has no scaled() model")

    def __repr__(self) -> str:
        p = self.params()
        kind = p.get("type", type(self).__name__)
        return f"<{type(self).__name__} {kind} {self.width}x{self.height}>"


#: Largest |normalised residual| accepted from an iterative inverse (about 1e-8 px).
INVERSE_TOLERANCE = 1e-11

# Parameter checks shared by every model --------------------------------------------------
#
# Each check raises CalibrationError naming the field, its value and the sane range. The
# ranges are wide: every real calibration of the shared data sets and the repository
# (71- to 235-degree lenses, 640x400 to 1920x1208) passes with a margin of ~100x or more;
# what they refuse are numbers no lens has (NaN, 1e300, a centre 1e4 px off the image).

#: Largest image side, pixels.
MAX_SIDE_PX = 65535
#: Largest image (pixels) a camera model may describe: 2**26, e.g. 8192 x 8192.
MAX_PIXELS = 1 << 26
#: Focal lengths (pixels per radian at the axis, or per unit of the normalised plane) are
#: accepted in this range times the image diagonal; real calibrations have 0.09 .. 0.41.
FOCAL_PER_DIAGONAL = (1e-3, 1e3)
#: Points sampled per image side by :func:`check_coverage`.
COVERAGE_GRID = 128


def check_finite(
    name: str,
    value: Any,
    low: float = -np.inf,
    high: float = np.inf,
    *,
    open_low: bool = False,
    open_high: bool = False,
    note: str = "",
) -> float:
    """``value`` as a finite float in the range, or raise ``CalibrationError``.

    The message names the field, the value and the range (``note``, e.g. the unit and
    where the range comes from, follows it in parentheses).
    """
    span = f"{'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
    span += f" ({note})" if note else ""
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError) as exc:
        raise CalibrationError(f"{name} must be a number in {span}, got {value!r:.80}") from exc
    if not np.isfinite(v):
        raise CalibrationError(f"{name} must be finite, got {v}; the sane range is {span}")
    above = low < v if open_low else low <= v
    below = v < high if open_high else v <= high
    if not (above and below):
        raise CalibrationError(f"{name} = {v} is outside the sane range {span}")
    return v


def check_size_hw(size_hw: Any) -> tuple[int, int]:
    """``(height, width)`` as two ints in ``1..MAX_SIDE_PX``, or raise ``CalibrationError``."""
    want = f"image size must be two integers (height, width) in [1, {MAX_SIDE_PX}] px"
    try:
        h, w = (float(v) for v in size_hw)
    except (TypeError, ValueError, OverflowError) as exc:
        raise CalibrationError(f"{want}, got {size_hw!r:.80}") from exc
    for side, v in (("height", h), ("width", w)):
        if not (np.isfinite(v) and v == int(v) and 1 <= v <= MAX_SIDE_PX):
            raise CalibrationError(f"{want}; the {side} is {v:g} (size_hw = {size_hw!r:.80})")
    if h * w > MAX_PIXELS:
        # the ring tables grow with the pixel count (12 B/px, more for the exact layout)
        raise CalibrationError(
            f"image size {int(w)}x{int(h)} has {h * w:.0f} pixels, more than the {MAX_PIXELS} "
            f"(a {int(MAX_PIXELS**0.5)}x{int(MAX_PIXELS**0.5)} image) a detector can table"
        )
    return int(h), int(w)


def check_focal(name: str, value: Any, size_hw: tuple[int, int]) -> float:
    """A focal length (pixels) within :data:`FOCAL_PER_DIAGONAL` times the image diagonal."""
    diag = float(np.hypot(*size_hw))
    lo, hi = FOCAL_PER_DIAGONAL
    note = f"px: {lo:g} .. {hi:g} x the image diagonal of {diag:.0f} px"
    return check_finite(name, value, lo * diag, hi * diag, note=note)


def check_principal_point(
    name_x: str, x: Any, name_y: str, y: Any, size_hw: tuple[int, int]
) -> tuple[float, float]:
    """``(x, y)`` (column, row) inside ``[-w, 2w] x [-h, 2h]``: within one image of it.

    Real principal points lie near the image centre; one far outside leaves no ray of
    the lens on the image, and makes the radial ring table span the distance.
    """
    h, w = size_hw
    note = "px: within one image width / height of the image"
    return (
        check_finite(name_x, x, -w, 2.0 * w, note=note),
        check_finite(name_y, y, -h, 2.0 * h, note=note),
    )


def as_coefficients(name: str, values: Any, sizes: Sequence[int]) -> np.ndarray:
    """``values`` as float64 ``[N]`` with ``N`` in ``sizes``, or raise ``CalibrationError``.

    Only the shape is checked here: each model bounds its own coefficients.
    """
    try:
        arr = np.asarray(values, dtype=np.float64).ravel()
    except (TypeError, ValueError, OverflowError) as exc:
        raise CalibrationError(f"{name} must be numbers, got {values!r:.80}") from exc
    if arr.size not in sizes:
        want = (
            f"{sizes[0]}..{sizes[-1]}"
            if isinstance(sizes, range)
            else " or ".join(str(n) for n in sizes)
        )
        raise CalibrationError(f"{name} needs {want} values, got {arr.size}")
    return arr


def check_coverage(model: CameraModel) -> None:
    """Raise ``CalibrationError`` when no pixel of the image sees a valid ray.

    Such a model (a principal point off the image, a field of view too small to reach
    it) would give no keypoints forever. The check unprojects a grid of at most
    :data:`COVERAGE_GRID` x :data:`COVERAGE_GRID` pixels (every pixel of a small image)
    and the 9 x 9 pixels of the image nearest the principal point: the valid region of a
    central lens surrounds the principal point, so when any pixel is valid those are.
    """
    h, w = model.size_hw
    xs = np.unique(np.round(np.linspace(0.0, w - 1.0, min(w, COVERAGE_GRID))))
    ys = np.unique(np.round(np.linspace(0.0, h - 1.0, min(h, COVERAGE_GRID))))
    grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    near = np.clip(np.round(model.principal_point_xy), 0.0, (w - 1.0, h - 1.0))
    patch = near + np.stack(np.meshgrid(np.arange(-4, 5), np.arange(-4, 5)), -1).reshape(-1, 2)
    points = np.concatenate([grid, np.clip(patch, 0.0, (w - 1.0, h - 1.0))])
    with np.errstate(all="ignore"):
        _, ok = model.unproject(points)
    if not ok.any():
        cx, cy = model.principal_point_xy
        raise CalibrationError(
            f"no pixel of the {w}x{h} image lies inside the valid field of view of this "
            f"{type(model).__name__} (incidence up to {np.rad2deg(model.max_incidence):.1f} "
            f"deg about the principal point ({cx:g}, {cy:g}) px; {len(points)} pixels "
            "checked): there would be nothing to detect"
        )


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
        fx, fy: focal lengths, pixels (per unit of the normalised plane); each in
            1e-3 .. 1e3 times the image diagonal, and fx / fy in [0.2, 5].
        cx, cy: principal point (x = column, y = row), pixels; in [-w, 2w] x [-h, 2h].
        size_hw: image (height, width) in pixels, integers in 1..65535.
        skew: ``K[0, 1]`` in pixels (0 for nearly every camera); |skew| <= fx / 2.

    Subclasses finish their constructor with :func:`check_coverage`.

    Raises:
        CalibrationError: a non-finite or out-of-range entry of K or of the image size
            (the message names the field, its value and the sane range).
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
        self.size_hw = check_size_hw(size_hw)
        self.fx = check_focal("fx", fx, self.size_hw)
        self.fy = check_focal("fy", fy, self.size_hw)
        check_finite("fx / fy", self.fx / self.fy, 0.2, 5.0, note="the pixel aspect ratio")
        self.cx, self.cy = check_principal_point("cx", cx, "cy", cy, self.size_hw)
        note = "px: at most half of fx either way"
        self.skew = check_finite("skew", skew, -0.5 * self.fx, 0.5 * self.fx, note=note)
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

    def _scaled(self, factor: float, size_hw: tuple[int, int]) -> CameraModel:
        from .loaders import from_params  # the loaders import every model class

        p = self.params()
        p["fx"], p["fy"], p["skew"] = self.fx * factor, self.fy * factor, self.skew * factor
        p["cx"], p["cy"] = (self.cx + 0.5) * factor - 0.5, (self.cy + 0.5) * factor - 0.5
        p["size_hw"] = list(size_hw)
        return from_params(p)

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
