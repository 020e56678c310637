"""The compact radial ring table: one ring per lens radius, not one per pixel.

Central lens models are radially symmetric in their sensor plane: OCamCalib's
polynomial depends only on the radius before the affine stretch (Scaramuzza's
OCamCalib), and the equidistant, Kannala-Brandt, unified / EUCM / double-sphere models
depend only on it after scaling by (fx, fy). The sphere rings of the 2010 ETH ASL report
inherit the symmetry: rotating a pixel about the principal point (in the sensor plane)
rotates its ring. So the ring's affine parameters (:func:`.geometry.fit_affine`) are
tabulated once along one radius, at ``step`` px, in sensor-plane coordinates ``uv``
(``pixel - centre = B uv``); any pixel's ring is then

    t_uv = R(phi) t0(rho),   N_uv = R(phi) N0(rho) R(-s phi),   t = B t_uv,  M = B N_uv,

with ``(rho, phi)`` the pixel's polar coordinates in ``uv`` and ``s = +-1`` the
handedness of the ring's angle against ``phi`` (found numerically). The table's size
depends on the lens radius only: 6 float32 per 0.25 px, ~140 KB for a 2048x2048 image.
It is bounded by the image, not by the model's numbers: a table longer than
:data:`MAX_SPAN_DIAGONALS` image diagonals (a principal point far off the image, which
the camera models refuse, but a user's own model may not) is not built, and the caller
falls back to evaluating the ring function at every pixel (in bounded chunks).

Symmetry is never assumed: :func:`build_radial` checks the prediction against the ring
function itself at sampled pixels and returns None when they differ by more than
:data:`RADIAL_TOL_PX` (a ring that is not radially symmetric, a tangential distortion),
and the caller falls back to evaluating the ring function at every pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera.base import CameraModel
from .geometry import RingMode, affine_ring, fit_affine

#: Radial sampling step of the table, sensor-plane pixels.
RADIAL_STEP_PX = 0.25
#: Largest accepted difference between predicted and true ring points, pixels.
RADIAL_TOL_PX = 0.02
#: Pixels at which symmetry is checked.
CHECK_PIXELS = 1500
#: Longest table, as a radius in diagonals of the image (in the symmetric plane). Any
#: principal point the camera models accept, within one image size of the image, needs
#: at most 2 (a centred one 0.5): at most 10 entries per pixel of the diagonal at 0.25 px.
MAX_SPAN_DIAGONALS = 2.5
#: Ring centres evaluated at once while tabulating (bounds the float64 temporaries).
TABLE_CHUNK = 1 << 14


def radial_frame(model: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """``(centre_xy [2], B [2, 2])`` with ``pixel - centre = B uv`` (uv: symmetric plane)."""
    centre = np.asarray(model.principal_point_xy, dtype=np.float64)
    affine = getattr(model, "affine", None)
    if affine is not None and len(affine) == 3:
        # OCamCalib: (row, col) - (xc, yc) = [[c, d], [e, 1]] (u, v); x = col, y = row.
        c, d, e = affine
        return centre, np.array([[e, 1.0], [c, d]], dtype=np.float64)
    fx, fy = getattr(model, "fx", None), getattr(model, "fy", None)
    if fx is not None and fy is not None and fx > 0:
        return centre, np.diag([1.0, float(fy) / float(fx)])
    return centre, np.eye(2)


def table_length(
    size_hw: tuple[int, int], centre: np.ndarray, binv: np.ndarray, step: float
) -> int | None:
    """Entries of the table that reaches every pixel of the image; None when it would
    exceed :data:`MAX_SPAN_DIAGONALS` image diagonals (measured in the symmetric plane).

    Only image pixels are ever expanded from the table, so its length is the farthest
    corner's radius; a centre within ``[-w, 2w] x [-h, 2h]`` puts every corner within
    ``(2w, 2h)`` of it, at most 2 diagonals away.
    """
    h, w = size_hw
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], dtype=np.float64)
    uv = (corners - centre) @ binv.T
    rho_max = float(np.hypot(uv[:, 0], uv[:, 1]).max()) + 2 * step
    diagonal = float(np.linalg.norm(np.array([[w, h], [w, -h]], float) @ binv.T, axis=1).max())
    if not rho_max <= MAX_SPAN_DIAGONALS * diagonal + 4 * step:
        return None
    return int(np.ceil(rho_max / step)) + 2


@dataclass(frozen=True)
class RadialTable:
    """Affine ring parameters along one sensor-plane radius.

    Attributes:
        table: ``[R, 6]`` float64 ``(t0u, t0v, N00, N01, N10, N11)`` at ``rho = i * step``
            (NaN where the ring function fails).
        centre_xy: principal point, pixels.
        b: ``[2, 2]`` sensor plane -> pixel matrix.
        handedness: ``s`` of the module docstring, +1 or -1.
        step: radial step, pixels.
        check_error_px: largest deviation from the ring function's own affine fit seen
            at the check pixels.
    """

    table: np.ndarray
    centre_xy: np.ndarray
    b: np.ndarray
    handedness: float
    step: float
    check_error_px: float

    @property
    def nbytes(self) -> int:
        """Bytes of the table as the kernels hold it (float32) plus its 12-float frame."""
        return int(self.table.shape[0] * 6 * 4 + 12 * 4)

    def frame(self) -> np.ndarray:
        """The 12 float32 frame constants the radial kernels read."""
        binv = np.linalg.inv(self.b)
        return np.array(
            [*self.centre_xy, *binv.ravel(), *self.b.ravel(), self.handedness, 1.0 / self.step],
            dtype=np.float32,
        )

    def kernel_table(self) -> np.ndarray:
        return np.nan_to_num(self.table, nan=0.0).astype(np.float32)

    def expand(self, xy: np.ndarray, s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Affine parameters ``[N, 6]`` (pixel frame, px) at pixels ``xy``; and validity."""
        s = self.handedness if s is None else s
        d = xy - self.centre_xy[None, :]
        uv = d @ np.linalg.inv(self.b).T
        rho = np.hypot(uv[:, 0], uv[:, 1])
        safe = np.where(rho > 1e-9, rho, 1.0)
        cp = np.where(rho > 1e-9, uv[:, 0] / safe, 1.0)
        sp = np.where(rho > 1e-9, uv[:, 1] / safe, 0.0)
        fi = np.minimum(rho / self.step, len(self.table) - 1.0)
        i0 = np.minimum(fi.astype(np.int64), len(self.table) - 2)
        a = (fi - i0)[:, None]
        r = (1.0 - a) * self.table[i0] + a * self.table[i0 + 1]
        valid = np.isfinite(r).all(axis=1)
        r = np.nan_to_num(r)
        # same formulas as kernels.sampling.radial_words, in float64
        tu0 = cp * r[:, 0] - sp * r[:, 1]
        tu1 = sp * r[:, 0] + cp * r[:, 1]
        a00 = r[:, 2] * cp - r[:, 3] * s * sp
        a01 = r[:, 2] * s * sp + r[:, 3] * cp
        a10 = r[:, 4] * cp - r[:, 5] * s * sp
        a11 = r[:, 4] * s * sp + r[:, 5] * cp
        n00, n01 = cp * a00 - sp * a10, cp * a01 - sp * a11
        n10, n11 = sp * a00 + cp * a10, sp * a01 + cp * a11
        (b00, b01), (b10, b11) = self.b
        t = (b00 * tu0 + b01 * tu1, b10 * tu0 + b11 * tu1)
        m0 = (b00 * n00 + b01 * n10, b10 * n00 + b11 * n10)
        m1 = (b00 * n01 + b01 * n11, b10 * n01 + b11 * n11)
        out = np.stack([*t, *m0, *m1], axis=1)
        return out, valid


def build_radial(
    model: CameraModel,
    mode: RingMode,
    rc: float,
    k: float,
    check_xy: np.ndarray,
    step: float = RADIAL_STEP_PX,
) -> RadialTable | None:
    """Tabulate ``mode``'s ring along a radius; None where the ring is not radially symmetric.

    Args:
        model: the camera model.
        mode: a registered ring mode (non-uniform).
        rc, k: the ring's parameters.
        check_xy: ``[N, 2]`` valid pixels at which the prediction is checked against the
            ring function (the caller samples them over the tested area).
        step: radial step of the table, pixels.
    """
    centre, b = radial_frame(model)
    if not (np.isfinite(centre).all() and np.isfinite(b).all() and abs(np.linalg.det(b)) > 0):
        return None
    binv = np.linalg.inv(b)
    n = table_length(model.size_hw, centre, binv, step)
    if n is None:
        return None
    rhos = np.arange(n) * step
    # the table's radius runs along +u; its pixels need not lie inside the image
    centres = centre[None, :] + np.stack([rhos, np.zeros_like(rhos)], axis=1) @ b.T
    params = np.zeros((n, 6))
    ok = np.zeros(n, dtype=bool)
    for start in range(0, n, TABLE_CHUNK):
        part = slice(start, start + TABLE_CHUNK)
        ring_xy, ok[part] = mode.fn(model, centres[part], float(rc), float(k))
        offs = ring_xy - centres[part, None, :]
        ok[part] &= np.isfinite(offs).all(axis=(1, 2))
        params[part] = fit_affine(np.where(np.isfinite(offs), offs, 0.0))
    tu = params[:, 0:2] @ binv.T
    m = np.stack([params[:, 2:4], params[:, 4:6]], axis=2)  # [R, 2, 2], columns m0, m1
    nu = binv[None] @ m
    table = np.concatenate([tu, nu.reshape(-1, 4)], axis=1)
    table[~ok] = np.nan
    if len(check_xy) == 0:
        return None
    true_xy, true_ok = mode.fn(model, check_xy, float(rc), float(k))
    true_fit = fit_affine(np.nan_to_num(true_xy - check_xy[:, None, :]))
    best = None
    for s in (1.0, -1.0):
        cand = RadialTable(table, centre, b, s, step, 0.0)
        pred, valid = cand.expand(check_xy)
        use = valid & true_ok
        if use.sum() < 0.9 * true_ok.sum() or not use.any():
            continue
        err = float(np.abs(affine_ring(pred[use]) - affine_ring(true_fit[use])).max())
        if best is None or err < best.check_error_px:
            best = RadialTable(table, centre, b, s, step, err)
    if best is None or best.check_error_px > RADIAL_TOL_PX:
        return None
    return best
