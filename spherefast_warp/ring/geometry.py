"""Sampling-ring geometries: where the 16 FAST samples of each pixel lie (float64).

A ring mode is a function ``(model, centres_xy[N, 2], rc, k) -> (ring_xy[N, 16, 2], ok[N])``
that returns the 16 sample positions (absolute pixel coordinates) around each centre, in
the order of OpenCV's FAST circle (starting below the pixel, turning towards +x).
Modes register themselves in :data:`RING_MODES`; adding a geometry is one function.

Sphere rings follow the 2010 ETH ASL report "Corner extraction in Omnidirectional
Images": the pixel is lifted to its bearing, 16 points are placed on the cone of angular
radius ``alpha`` around it, and projected back through the lens model. ``alpha = r / f0``
with ``f0`` the lens's pixels-per-radian at the optical axis, so ``r`` is a radius in
centre-equivalent pixels (at the image centre the ring is the classic 3-px circle).

Every stored layout starts from a ring's least-squares affine form ``t + M (cos a_k,
sin a_k)`` (:func:`fit_affine`), which lives here beside the angles ``a_k`` it uses.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..camera.base import CameraModel

#: OpenCV's radius-3 Bresenham circle (dx, dy), in OpenCV's order (Rosten & Drummond 2006).
PLANAR_OFFSETS = np.stack(
    [
        [0, 1, 2, 3, 3, 3, 2, 1, 0, -1, -2, -3, -3, -3, -2, -1],  # dx
        [3, 3, 2, 1, 0, -1, -2, -3, -3, -3, -2, -1, 0, 1, 2, 3],  # dy
    ],
    axis=1,
).astype(np.float64)

#: Angle of each ring point, matching PLANAR_OFFSETS' order (x right, y down).
RING_ANGLES = np.pi / 2 - 2 * np.pi * np.arange(16) / 16

_COS = np.cos(RING_ANGLES)
_SIN = np.sin(RING_ANGLES)

RingFn = Callable[[CameraModel, np.ndarray, float, float], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class RingMode:
    """A registered ring geometry."""

    name: str
    fn: RingFn
    uniform: bool  # the same pixel offsets for every pixel (no per-pixel LUT needed)
    default_k: float
    doc: str


RING_MODES: dict[str, RingMode] = {}


def register_ring(name: str, *, uniform: bool = False, default_k: float = 0.0, doc: str = ""):
    """Decorator registering a ring function under ``name``."""

    def wrap(fn: RingFn) -> RingFn:
        RING_MODES[name] = RingMode(name, fn, uniform, default_k, doc or (fn.__doc__ or ""))
        return fn

    return wrap


def sphere_ring(bearings: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """16 unit vectors on the cone of half-angle ``alpha`` (radians) around each bearing.

    The tangent frame is the minimal rotation taking the optical axis to the bearing, so
    orientation is consistent over the whole sphere (singular only at incidence 180 deg).

    Args:
        bearings: ``[N, 3]`` unit vectors.
        alpha: ``[N]`` cone half-angles, radians.

    Returns:
        ``[N, 16, 3]`` unit vectors.
    """
    b = bearings[:, None, :]
    sa = np.sin(alpha)[:, None]
    ca = np.cos(alpha)[:, None]
    v = np.stack(
        [
            sa * _COS[None, :],
            sa * _SIN[None, :],
            np.broadcast_to(ca, (len(alpha), 16)),
        ],
        axis=-1,
    )
    # Rodrigues for the rotation z -> b: R v = v + w x v + w x (w x v) / (1 + c), w = z x b.
    w = np.stack([-b[..., 1], b[..., 0], np.zeros_like(b[..., 0])], axis=-1)
    c = b[..., 2:3]
    wxv = np.cross(w, v)
    out = v + wxv + np.cross(w, wxv) / np.maximum(1.0 + c, 1e-12)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def fit_affine(offsets: np.ndarray) -> np.ndarray:
    """Least-squares ``t + M c_k`` fit of ``[N, 16, 2]`` ring offsets.

    Returns ``[N, 6]`` float64 ``(tx, ty, m00, m10, m01, m11)``: with 16 equally spaced
    angles the fit is the mean plus the first Fourier harmonic.
    """
    t = offsets.mean(axis=1)
    m0 = (offsets * _COS[None, :, None]).sum(axis=1) / 8.0
    m1 = (offsets * _SIN[None, :, None]).sum(axis=1) / 8.0
    return np.concatenate([t, m0, m1], axis=1)


def affine_ring(params: np.ndarray) -> np.ndarray:
    """``[N, 6]`` affine parameters -> ``[N, 16, 2]`` float ring offsets."""
    t, m0, m1 = params[:, None, 0:2], params[:, None, 2:4], params[:, None, 4:6]
    return t + m0 * _COS[None, :, None] + m1 * _SIN[None, :, None]


def _project_ring(model: CameraModel, centres: np.ndarray, alpha: np.ndarray):
    bearings, ok = model.unproject(centres)
    pts = sphere_ring(bearings, alpha).reshape(-1, 3)
    xy, valid = model.project(pts)
    ok = ok & valid.reshape(-1, 16).all(axis=1) & (bearings[:, 2] > -0.985)
    return xy.reshape(-1, 16, 2), ok


def radial_distance(model: CameraModel, centres: np.ndarray) -> np.ndarray:
    """Distance (pixels) of each centre from the principal point."""
    cx, cy = model.principal_point_xy
    return np.hypot(centres[:, 0] - cx, centres[:, 1] - cy)


@register_ring("planar", uniform=True, doc="OpenCV's integer radius-3 circle (original FAST)")
def _planar(model, centres, rc, k):
    ring = centres[:, None, :] + PLANAR_OFFSETS[None, :, :]
    return ring, np.ones(len(centres), dtype=bool)


@register_ring("circle", uniform=True, doc="a perfect radius-rc image circle, bilinear")
def _circle(model, centres, rc, k):
    offs = rc * np.stack([_COS, _SIN], axis=1)
    return centres[:, None, :] + offs[None, :, :], np.ones(len(centres), dtype=bool)


@register_ring("constant", doc="sphere cone, alpha = rc / f0 (rc px at the optical axis)")
def _constant(model, centres, rc, k):
    alpha = np.full(len(centres), rc / model.focal_px)
    return _project_ring(model, centres, alpha)


@register_ring("linear", default_k=0.005, doc="sphere cone, r = rc + k * rho")
def _linear(model, centres, rc, k):
    alpha = (rc + k * radial_distance(model, centres)) / model.focal_px
    return _project_ring(model, centres, alpha)


@register_ring("lens", default_k=1.0, doc="sphere cone, r = rc + k |f(rho + 3) - f(rho)|")
def _lens(model, centres, rc, k):
    rho = radial_distance(model, centres)
    r = rc + k * np.abs(model.radial_f(rho + 3.0) - model.radial_f(rho))
    return _project_ring(model, centres, r / model.focal_px)


@register_ring("shape", doc="sphere cone rescaled per pixel to a mean image radius of rc px")
def _shape(model, centres, rc, k):
    """Keep the lens's local ring shape (anisotropy, orientation) at a fixed pixel size."""
    alpha = np.full(len(centres), rc / model.focal_px)
    for _ in range(2):
        ring, ok = _project_ring(model, centres, alpha)
        mean_r = np.linalg.norm(ring - centres[:, None, :], axis=2).mean(axis=1)
        alpha = alpha * rc / np.where(ok & (mean_r > 1e-6), mean_r, rc)
    return _project_ring(model, centres, alpha)
