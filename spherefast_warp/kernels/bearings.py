"""Pixel -> unit bearing on the device, one ``@wp.func`` per camera-model family.

The detector lifts each final keypoint to its bearing in a kernel on its own device
instead of calling the host's float64 ``model.unproject``. :func:`device_model` turns a
camera model into a :class:`DeviceModel`: a family name ``kind``, which picks the
``@wp.func`` when a kernel is built (:func:`bearing_func`), and a flat float64 vector
``params`` of the model's constants, passed to the kernel as an array. Every function has
the signature ``unproject_<kind>(params: wp.array(dtype=wp.float64), x: float, y: float)
-> wp.vec3`` (x = column, y = row, pixels) and returns the unit bearing in the OpenCV
camera frame (x right, y down, z forward).

``params`` layouts (``K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]``):

=================  ==========================================================================
kind               params
=================  ==========================================================================
``ocam``           ``xc, yc, ai00, ai01, ai10, ai11, a0, a1, ..., aN`` (centre row, column;
                   the inverse of the affine ``[[c, d], [e, 1]]``; the direct polynomial)
``equidistant``    ``f, cx, cy``
``kannala_brandt`` ``fx, fy, cx, cy, skew, k1, k2, k3, k4, theta_max`` (theta_max: where
                   ``theta_d(theta)`` stops increasing, radians)
``unified``        ``fx, fy, cx, cy, skew, k1, k2, p1, p2, k3, xi`` (k3 = 0)
``eucm``           ``fx, fy, cx, cy, skew, alpha, beta``
``double_sphere``  ``fx, fy, cx, cy, skew, xi, alpha``
``pinhole_radtan`` ``fx, fy, cx, cy, skew, k1, k2, p1, p2, k3``
=================  ==========================================================================

Accuracy: within 1e-5 rad of the host's float64 ``unproject`` at every pixel the host
calls valid (``tests/test_bearings_device.py`` measures each model on a dense grid).
Arithmetic is float32 except where float32 cannot meet that (see the comments).

Validity is not computed here: the caller knows it (the LUT's mask; a keypoint is only
found where the mask holds). At a pixel the host calls invalid the result is still finite:
a unit vector from the model's formula with its square roots clamped at 0 (meaningless),
or ``(0, 0, 0)`` where the formula has no finite value.

References:
    D. Scaramuzza et al., "A Toolbox for Easily Calibrating Omnidirectional Cameras",
    IROS 2006 (``cam2world``); J. Kannala, S. S. Brandt, TPAMI 2006; C. Mei, P. Rives,
    ICRA 2007; B. Khomutenko et al., RA-L 2016; V. Usenko et al., "The Double Sphere
    Camera Model", 3DV 2018; D. C. Brown, 1966 (radtan).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import numpy as np
import warp as wp

from ..camera import (
    CameraModel,
    DoubleSphereModel,
    EquidistantModel,
    EUCMModel,
    KannalaBrandtModel,
    OCamModel,
    PinholeRadtanModel,
    UnifiedModel,
)
from ..errors import CalibrationError, ParameterError

#: Most Newton steps of the Kannala-Brandt theta solve (from theta = |m|) and of the 2x2
#: radtan undistortion (from the distorted point); both stop once a step is below 1e-10.
#: The tested lenses without a fold in the image converge within 5 steps; pixels next to
#: a fold of the lens map (where the host's valid region ends) took up to 11, so 16 leaves
#: a margin. The early exit matters on the CPU (3x faster than always taking 16 steps).
KB_NEWTON_MAX_STEPS = wp.constant(16)
RADTAN_NEWTON_MAX_STEPS = wp.constant(16)


@dataclasses.dataclass(frozen=True, eq=False)
class DeviceModel:
    """A camera model as a device kernel sees it.

    Attributes:
        kind: the model family, a key of :data:`BEARING_FUNCS`.
        params: float64 ``[P]`` constants, laid out per ``kind`` (module docstring);
            read-only.
    """

    kind: str
    params: np.ndarray

    def to_warp(self, device: str) -> wp.array:
        """``params`` as a float64 Warp array on ``device`` (the kernels' first argument)."""
        return wp.array(self.params, dtype=wp.float64, device=device)


# Device functions ------------------------------------------------------------------------
#
# Why float64 in the K-matrix models: each of them inverts a map whose Jacobian is singular
# on the rim of its valid region (the fold of theta_d(theta) or of radtan, the square roots
# of the unified / EUCM / double-sphere lifts that reach 0 there). A float32 normalised
# point (relative error 6e-8) is amplified there: float32 versions measured 3.3e-5 rad
# (double sphere), 1.6e-5 rad (unified, xi > 1) and 7.6e-6 rad (Kannala-Brandt) at
# sub-pixel positions near the rim; float64 gives 6e-8 (the float32 output's rounding).
# The forward maps (OCamCalib, equidistant) have no such rim and stay float32.

_F0 = wp.constant(wp.float64(0.0))
_F1 = wp.constant(wp.float64(1.0))
_F2 = wp.constant(wp.float64(2.0))
_F3 = wp.constant(wp.float64(3.0))
_F5 = wp.constant(wp.float64(5.0))
_F6 = wp.constant(wp.float64(6.0))
_F7 = wp.constant(wp.float64(7.0))
_F9 = wp.constant(wp.float64(9.0))
_TINY = wp.constant(wp.float64(1e-12))
_NEWTON_TOL = wp.constant(wp.float64(1e-10))


@wp.func
def _unit_or_zero(v: wp.vec3) -> wp.vec3:
    """``v / |v|``, or (0, 0, 0) where that is not finite (outside the valid region only)."""
    u = v / wp.length(v)
    if not (wp.isfinite(u[0]) and wp.isfinite(u[1]) and wp.isfinite(u[2])):
        u = wp.vec3(0.0, 0.0, 0.0)
    return u


@wp.func
def _unit_or_zero64(v: wp.vec3d) -> wp.vec3:
    """``v / |v|`` rounded to float32, or (0, 0, 0) where that is not finite."""
    u = v / wp.length(v)
    return _unit_or_zero(wp.vec3(wp.float32(u[0]), wp.float32(u[1]), wp.float32(u[2])))


@wp.func
def _normalised(params: wp.array(dtype=wp.float64), x: float, y: float) -> wp.vec2d:
    """``K^-1 (x, y, 1)``, the point on the normalised plane (params 0..4 are K)."""
    my = (wp.float64(y) - params[3]) / params[1]
    mx = (wp.float64(x) - params[2] - params[4] * my) / params[0]
    return wp.vec2d(mx, my)


@wp.func
def _radtan_undistort(params: wp.array(dtype=wp.float64), md: wp.vec2d) -> wp.vec2d:
    """Invert radtan ``(k1, k2, p1, p2, k3)`` = params 5..9 by Newton from ``md``."""
    k1 = params[5]
    k2 = params[6]
    p1 = params[7]
    p2 = params[8]
    k3 = params[9]
    x = md[0]
    y = md[1]
    for _ in range(RADTAN_NEWTON_MAX_STEPS):
        r2 = x * x + y * y
        radial = _F1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = _F2 * (k1 + r2 * (_F2 * k2 + _F3 * k3 * r2))
        xy2 = _F2 * x * y
        ex = x * radial + p1 * xy2 + p2 * (r2 + _F2 * x * x) - md[0]
        ey = y * radial + p1 * (r2 + _F2 * y * y) + p2 * xy2 - md[1]
        j00 = radial + x * x * dradial + _F2 * p1 * y + _F6 * p2 * x
        j01 = x * y * dradial + _F2 * p1 * x + _F2 * p2 * y
        j11 = radial + y * y * dradial + _F6 * p1 * y + _F2 * p2 * x
        det = j00 * j11 - j01 * j01
        sx = (j11 * ex - j01 * ey) / det
        sy = (j00 * ey - j01 * ex) / det
        x = x - sx
        y = y - sy
        if wp.abs(sx) + wp.abs(sy) <= _NEWTON_TOL:
            break
    return wp.vec2d(x, y)


@wp.func
def unproject_ocam(params: wp.array(dtype=wp.float64), x: float, y: float) -> wp.vec3:
    """OCamCalib ``cam2world``: ``(u, v) = A^-1 (row - xc, col - yc)``, ``z = pol(rho)``."""
    r = y - wp.float32(params[0])
    c = x - wp.float32(params[1])
    u = wp.float32(params[2]) * r + wp.float32(params[3]) * c
    v = wp.float32(params[4]) * r + wp.float32(params[5]) * c
    rho = wp.sqrt(u * u + v * v)
    # float32 Horner is enough for the direct polynomial: 5.5e-7 rad at worst on every real
    # file here (the long *inverse* polynomial, which needs float64, is not used).
    n = params.shape[0]
    z = wp.float32(0.0)  # a dynamic variable: the loop below mutates it
    for k in range(n - 6):
        z = z * rho + wp.float32(params[n - 1 - k])
    # Toolbox frame (x = row, y = column, scene at -z) -> OpenCV (y, x, -z).
    return _unit_or_zero(wp.vec3(v, u, -z))


@wp.func
def unproject_equidistant(params: wp.array(dtype=wp.float64), x: float, y: float) -> wp.vec3:
    """Equidistant fisheye: incidence ``theta = r / f``."""
    f = wp.float32(params[0])
    dx = x - wp.float32(params[1])
    dy = y - wp.float32(params[2])
    r = wp.sqrt(dx * dx + dy * dy)
    theta = r / f
    s = wp.where(r > 0.0, wp.sin(theta) / r, 1.0 / f)
    return _unit_or_zero(wp.vec3(dx * s, dy * s, wp.cos(theta)))


@wp.func
def unproject_kannala_brandt(params: wp.array(dtype=wp.float64), x: float, y: float) -> wp.vec3:
    """Kannala-Brandt: solve ``theta (1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8) = |m|``."""
    m = _normalised(params, x, y)
    k1 = params[5]
    k2 = params[6]
    k3 = params[7]
    k4 = params[8]
    theta_max = params[9]
    td = wp.length(m)
    theta = wp.min(td, theta_max)
    for _ in range(KB_NEWTON_MAX_STEPS):
        t2 = theta * theta
        g = theta * (_F1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - td
        dg = _F1 + t2 * (_F3 * k1 + t2 * (_F5 * k2 + t2 * (_F7 * k3 + t2 * _F9 * k4)))
        step = g / wp.max(dg, _TINY)
        theta = wp.clamp(theta - step, _F0, theta_max)
        if wp.abs(step) <= _NEWTON_TOL:
            break
    s = wp.where(td > _F0, wp.sin(theta) / td, _F1)
    return _unit_or_zero64(wp.vec3d(m[0] * s, m[1] * s, wp.cos(theta)))


@wp.func
def unproject_unified(params: wp.array(dtype=wp.float64), x: float, y: float) -> wp.vec3:
    """Mei's unified model: undistort radtan, then the closed-form lift to the sphere."""
    mu = _radtan_undistort(params, _normalised(params, x, y))
    xi = params[10]
    r2 = mu[0] * mu[0] + mu[1] * mu[1]
    disc = _F1 + (_F1 - xi * xi) * r2
    factor = (xi + wp.sqrt(wp.max(disc, _F0))) / (_F1 + r2)
    return _unit_or_zero64(wp.vec3d(factor * mu[0], factor * mu[1], factor - xi))


@wp.func
def unproject_eucm(params: wp.array(dtype=wp.float64), x: float, y: float) -> wp.vec3:
    """Extended unified model (Khomutenko et al. 2016), closed form."""
    m = _normalised(params, x, y)
    a = params[5]
    beta = params[6]
    r2 = m[0] * m[0] + m[1] * m[1]
    root = wp.sqrt(wp.max(_F1 - (_F2 * a - _F1) * beta * r2, _F0))
    mz = (_F1 - a * a * beta * r2) / (a * root + _F1 - a)
    return _unit_or_zero64(wp.vec3d(m[0], m[1], mz))


@wp.func
def unproject_double_sphere(params: wp.array(dtype=wp.float64), x: float, y: float) -> wp.vec3:
    """Double sphere (Usenko et al. 2018, eq. 47), closed form."""
    m = _normalised(params, x, y)
    xi = params[5]
    a = params[6]
    r2 = m[0] * m[0] + m[1] * m[1]
    root = wp.sqrt(wp.max(_F1 - (_F2 * a - _F1) * r2, _F0))
    mz = (_F1 - a * a * r2) / (a * root + _F1 - a)
    disc = mz * mz + (_F1 - xi * xi) * r2
    k = (mz * xi + wp.sqrt(wp.max(disc, _F0))) / (mz * mz + r2)
    return _unit_or_zero64(wp.vec3d(k * m[0], k * m[1], k * mz - xi))


@wp.func
def unproject_pinhole_radtan(params: wp.array(dtype=wp.float64), x: float, y: float) -> wp.vec3:
    """Pinhole with radtan distortion: undistort, then ``(mx, my, 1)`` normalised."""
    mu = _radtan_undistort(params, _normalised(params, x, y))
    return _unit_or_zero64(wp.vec3d(mu[0], mu[1], _F1))


#: The device unprojection of each model family (``kind``).
BEARING_FUNCS: dict[str, Any] = {
    "ocam": unproject_ocam,
    "equidistant": unproject_equidistant,
    "kannala_brandt": unproject_kannala_brandt,
    "unified": unproject_unified,
    "eucm": unproject_eucm,
    "double_sphere": unproject_double_sphere,
    "pinhole_radtan": unproject_pinhole_radtan,
}


def bearing_func(kind: str) -> Any:
    """The ``@wp.func`` for ``kind``, to be chosen when a kernel is built.

    Use it as a compile-time constant of a kernel factory, e.g.
    ``unproject = bearing_func(kind)`` in the factory and ``unproject(params, x, y)`` in
    the kernel it returns (see :func:`bearings_kernel`).

    Raises:
        ParameterError: ``kind`` is not a key of :data:`BEARING_FUNCS`.
    """
    try:
        return BEARING_FUNCS[kind]
    except KeyError:
        raise ParameterError(
            f"no device unprojection for kind {kind!r}; known: {sorted(BEARING_FUNCS)}"
        ) from None


@functools.cache
def bearings_kernel(kind: str) -> wp.Kernel:
    """Kernel ``(params float64 [P], xy vec2 [N], out vec3 [N])``: ``out[i]`` = bearing of xy[i].

    Raises:
        ParameterError: unknown ``kind``.
    """
    unproject = bearing_func(kind)

    @wp.kernel(enable_backward=False, module="unique")
    def unproject_points(
        params: wp.array(dtype=wp.float64),
        xy: wp.array(dtype=wp.vec2),
        out: wp.array(dtype=wp.vec3),
    ):
        i = wp.tid()
        p = xy[i]
        out[i] = unproject(params, p[0], p[1])

    return unproject_points


# Host side: camera model -> DeviceModel -----------------------------------------------------


def _kmatrix(model: Any) -> list[float]:
    return [model.fx, model.fy, model.cx, model.cy, model.skew]


def _ocam(model: OCamModel) -> list[float]:
    ainv = np.linalg.inv(np.array([[model.affine[0], model.affine[1]], [model.affine[2], 1.0]]))
    return [*model.center_rc, *ainv.ravel(), *model.pol]


_DESCRIBE: dict[type, tuple[str, Callable[[Any], list[float]]]] = {
    OCamModel: ("ocam", _ocam),
    EquidistantModel: ("equidistant", lambda m: [m.f, *m.center_xy]),
    KannalaBrandtModel: (
        "kannala_brandt",
        lambda m: [*_kmatrix(m), *m.k, m.theta_mono],
    ),
    UnifiedModel: ("unified", lambda m: [*_kmatrix(m), *m.dist, m.xi]),
    EUCMModel: ("eucm", lambda m: [*_kmatrix(m), m.alpha, m.beta]),
    DoubleSphereModel: ("double_sphere", lambda m: [*_kmatrix(m), m.xi, m.alpha]),
    PinholeRadtanModel: ("pinhole_radtan", lambda m: [*_kmatrix(m), *m.dist]),
}


def device_model(model: CameraModel) -> DeviceModel | None:
    """The device description of ``model``, or None when there is no device unprojection.

    Dispatch is on the exact class: a subclass may change the map (override
    ``unproject``), so it gets None like any other unknown model, and the caller then
    unprojects on the host with ``model.unproject``.

    Example:
        >>> from spherefast_warp.camera import EquidistantModel
        >>> device_model(EquidistantModel(150.0, (319.5, 239.5), (480, 640), 190.0))
        DeviceModel(kind='equidistant', params=array([150. , 319.5, 239.5]))
    """
    entry = _DESCRIBE.get(type(model))
    if entry is None:
        return None
    kind, describe = entry
    params = np.array(describe(model), dtype=np.float64)
    params.setflags(write=False)
    return DeviceModel(kind, params)


def unproject_on_device(model: CameraModel, pixels_xy: Any, device: str) -> np.ndarray:
    """Unit bearings ``[N, 3]`` float32 (OpenCV frame) of ``pixels_xy`` ``[N, 2]``, on ``device``.

    The device counterpart of ``model.unproject`` (without its validity mask), used by the
    tests and as a reference for kernels that call :func:`bearing_func` themselves.

    Raises:
        CalibrationError: ``pixels_xy`` is not ``[N, 2]``.
        ParameterError: ``model`` has no device unprojection (:func:`device_model` is None).
    """
    dm = device_model(model)
    if dm is None:
        raise ParameterError(f"{type(model).__name__} has no device unprojection")
    xy = np.asarray(pixels_xy, dtype=np.float32)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise CalibrationError(f"pixels_xy must have shape [N, 2], got {xy.shape}")
    n = xy.shape[0]
    out = wp.empty(n, dtype=wp.vec3, device=device)
    if n:
        wp.launch(
            bearings_kernel(dm.kind),
            dim=n,
            inputs=[dm.to_warp(device), wp.array(xy, dtype=wp.vec2, device=device)],
            outputs=[out],
            device=device,
        )
    return out.numpy().reshape(n, 3)
