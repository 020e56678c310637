"""The extended unified camera model, EUCM (Basalt ``eucm``, Kalibr ``eucm-none``).

The unit sphere of the unified model becomes an ellipsoid of shape ``beta``:

    rho = sqrt(beta (x^2 + y^2) + z^2),  m = (x, y) / (alpha rho + (1 - alpha) z),
    pixel = K m.

Both directions are closed form; a point projects when ``z > -w rho`` with
``w = alpha / (1 - alpha)`` for ``alpha <= 0.5`` and ``(1 - alpha) / alpha`` otherwise,
and a pixel lifts when ``alpha <= 0.5`` or ``r^2 < 1 / (beta (2 alpha - 1))``.

References:
    B. Khomutenko, G. Garcia, P. Martinet, "An Enhanced Unified Camera Model",
    IEEE RA-L 1(1), 2016; Usenko et al., "The Double Sphere Camera Model", 3DV 2018,
    section 3.3; Basalt's ``ExtendedUnifiedCamera``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import KMatrixModel, check_coverage, check_finite


class EUCMModel(KMatrixModel):
    """Extended unified camera model (K plus ``alpha`` and ``beta``).

    With ``beta = 1`` it is the unified model with ``xi = alpha / (1 - alpha)`` and a
    focal length ``f / (1 - alpha)``; with ``alpha = 0`` a pinhole.

    Args:
        fx, fy, cx, cy: camera matrix, pixels; the ranges of :class:`~.base.KMatrixModel`
            (focal lengths 1e-3 .. 1e3 x the image diagonal, principal point in
            [-w, 2w] x [-h, 2h]).
        alpha: in [0, 1).
        beta: ellipsoid shape, in [1e-6, 1000] (> 0; real lenses have about 1).
        size_hw: image (height, width), integers in 1..65535.
        skew: ``K[0, 1]`` in pixels (0 in Basalt and Kalibr files).

    Raises:
        CalibrationError: a non-finite or out-of-range parameter (named, with its range),
            or a field of view that reaches no pixel of the image.

    Example:
        >>> cam = EUCMModel(150.0, 150.0, 319.5, 239.5, 0.6, 1.1, (480, 640))
        >>> px, ok = cam.project([[0.0, 0.0, 1.0]])
        >>> px.tolist(), ok.tolist()
        ([[319.5, 239.5]], [True])
    """

    model_type = "eucm"

    def __init__(
        self,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        alpha: float,
        beta: float,
        size_hw: tuple[int, int],
        skew: float = 0.0,
    ) -> None:
        super().__init__(fx, fy, cx, cy, size_hw, skew)
        self.alpha = check_finite("alpha", alpha, 0.0, 1.0, open_high=True)
        self.beta = check_finite("beta", beta, 1e-6, 1e3)
        a = self.alpha
        self._w = a / (1.0 - a) if a <= 0.5 else (1.0 - a) / a
        check_coverage(self)

    def _lift(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a, beta = self.alpha, self.beta
        r2 = m[:, 0] ** 2 + m[:, 1] ** 2
        ok = np.ones(r2.shape, dtype=bool) if a <= 0.5 else r2 < 1.0 / (beta * (2.0 * a - 1.0))
        root = np.sqrt(np.maximum(1.0 - (2.0 * a - 1.0) * beta * r2, 0.0))
        mz = (1.0 - a * a * beta * r2) / (a * root + 1.0 - a)
        ray = np.stack([m[:, 0], m[:, 1], mz], axis=1)
        return ray / np.linalg.norm(ray, axis=1, keepdims=True), ok

    def _project_unit(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = self.alpha
        x, y, z = b[:, 0], b[:, 1], b[:, 2]
        rho = np.sqrt(self.beta * (x * x + y * y) + z * z)
        den = a * rho + (1.0 - a) * z
        ok = (z > -self._w * rho) & (den > 0)
        return b[:, :2] / np.where(den > 0, den, 1.0)[:, None], ok

    def _incidence_limit(self) -> float:
        # z = -w rho on the unit sphere: cos(theta) = -w sqrt(beta / (1 - w^2 + w^2 beta)).
        w, beta = self._w, self.beta
        c = -w * np.sqrt(beta / (1.0 - w * w + w * w * beta))
        return float(np.arccos(np.clip(c, -1.0, 1.0)))

    def _axis_gain(self) -> float:
        return 1.0

    def _lens_params(self) -> dict[str, Any]:
        return {"alpha": self.alpha, "beta": self.beta}
