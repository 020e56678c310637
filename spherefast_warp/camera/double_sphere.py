"""The double sphere camera model (Basalt ``ds``, Kalibr ``ds-none``).

A bearing is projected through two unit spheres whose centres are ``xi`` apart, then
through a pinhole shifted by ``alpha / (1 - alpha)``:

    d1 = |X|,  d2 = |(x, y, xi d1 + z)|,
    m = (x, y) / (alpha d2 + (1 - alpha) (xi d1 + z)),  pixel = K m.

Both directions and the validity regions are closed form (Usenko et al., eqs. 40-47):
a point projects when ``z > -w2 d1`` and a pixel lifts when ``alpha <= 0.5`` or
``r^2 <= 1 / (2 alpha - 1)``, with ``w1 = alpha / (1 - alpha)`` for ``alpha <= 0.5`` and
``(1 - alpha) / alpha`` otherwise, ``w2 = (w1 + xi) / sqrt(2 w1 xi + xi^2 + 1)``.

References:
    V. Usenko, N. Demmel, D. Cremers, "The Double Sphere Camera Model", 3DV 2018;
    Basalt's ``DoubleSphereCamera``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import KMatrixModel, check_coverage, check_finite


class DoubleSphereModel(KMatrixModel):
    """Double sphere fisheye model (six parameters: K plus ``xi`` and ``alpha``).

    Args:
        fx, fy, cx, cy: camera matrix, pixels; the ranges of :class:`~.base.KMatrixModel`
            (focal lengths 1e-3 .. 1e3 x the image diagonal, principal point in
            [-w, 2w] x [-h, 2h]).
        xi: distance between the two sphere centres, in (-1, 1).
        alpha: pinhole shift, in [0, 1).
        size_hw: image (height, width), integers in 1..65535.
        skew: ``K[0, 1]`` in pixels (0 in Basalt and Kalibr files).

    Raises:
        CalibrationError: a non-finite or out-of-range parameter (named, with its range),
            or a field of view that reaches no pixel of the image.

    Example:
        >>> cam = DoubleSphereModel(150.0, 150.0, 319.5, 239.5, -0.2, 0.6, (480, 640))
        >>> px, ok = cam.project([[0.0, 0.0, 1.0]])
        >>> px.tolist(), ok.tolist()
        ([[319.5, 239.5]], [True])
    """

    model_type = "double_sphere"

    def __init__(
        self,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        xi: float,
        alpha: float,
        size_hw: tuple[int, int],
        skew: float = 0.0,
    ) -> None:
        super().__init__(fx, fy, cx, cy, size_hw, skew)
        self.xi = check_finite("xi", xi, -1.0, 1.0, open_low=True, open_high=True)
        self.alpha = check_finite("alpha", alpha, 0.0, 1.0, open_high=True)
        a, xi_ = self.alpha, self.xi
        w1 = a / (1.0 - a) if a <= 0.5 else (1.0 - a) / a
        self._w2 = (w1 + xi_) / np.sqrt(2.0 * w1 * xi_ + xi_ * xi_ + 1.0)
        check_coverage(self)

    def _lift(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a, xi = self.alpha, self.xi
        r2 = m[:, 0] ** 2 + m[:, 1] ** 2
        ok = np.ones(r2.shape, dtype=bool) if a <= 0.5 else r2 <= 1.0 / (2.0 * a - 1.0)
        root = np.sqrt(np.maximum(1.0 - (2.0 * a - 1.0) * r2, 0.0))
        mz = (1.0 - a * a * r2) / (a * root + 1.0 - a)
        disc = mz * mz + (1.0 - xi * xi) * r2
        ok &= disc >= 0
        k = (mz * xi + np.sqrt(np.maximum(disc, 0.0))) / (mz * mz + r2)
        bearings = np.stack([k * m[:, 0], k * m[:, 1], k * mz - xi], axis=1)
        return bearings, ok

    def _project_unit(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a, xi = self.alpha, self.xi
        x, y, z = b[:, 0], b[:, 1], b[:, 2]
        zs = xi + z  # d1 = 1 for a unit bearing
        d2 = np.sqrt(x * x + y * y + zs * zs)
        den = a * d2 + (1.0 - a) * zs
        ok = (z > -self._w2) & (den > 0)
        return b[:, :2] / np.where(den > 0, den, 1.0)[:, None], ok

    def _incidence_limit(self) -> float:
        return float(np.arccos(np.clip(-self._w2, -1.0, 1.0)))

    def _axis_gain(self) -> float:
        return 1.0 / (1.0 + self.xi)

    def _lens_params(self) -> dict[str, Any]:
        return {"xi": self.xi, "alpha": self.alpha}
