"""Bearing -> pixel on the device (``world2cam``), one ``@wp.func`` per camera-model family.

The counterpart of :mod:`spherefast_warp.kernels.bearings` for the other direction: the
sphere descriptor (:mod:`spherefast_warp.kernels.descriptor`) places points on the tangent
plane of a keypoint's bearing and projects them through the lens on the device.
:func:`projection_model` turns a camera model into a
:class:`~spherefast_warp.kernels.bearings.DeviceModel` whose ``params`` are laid out for
projection; :func:`projection_func` picks the ``@wp.func`` for its ``kind``. Every
function has the signature ``project_<kind>(params: wp.array(dtype=wp.float64), v:
wp.vec3d) -> wp.vec3d`` and returns ``(x, y, ok)``: the pixel (x = column, y = row) of the
ray ``v`` (OpenCV camera frame, any length > 0) and ``ok`` = 1 where the ray's incidence is
inside the model's :attr:`~spherefast_warp.camera.CameraModel.max_incidence`, else 0.

``params[0]`` is always ``cos(max_incidence)``; the rest, per kind:

=================  ======================================================================
kind               params[1:]
=================  ======================================================================
``ocam``           ``xc, yc, c, d, e, rho_max, a0, a1, ..., aN`` (centre row, column; the
                   affine; the end of the monotonic range; the direct polynomial)
``equidistant``    ``f, cx, cy``
``kannala_brandt`` ``fx, fy, cx, cy, skew, k1, k2, k3, k4``
``unified``        ``fx, fy, cx, cy, skew, k1, k2, p1, p2, k3, xi``
``eucm``           ``fx, fy, cx, cy, skew, alpha, beta``
``double_sphere``  ``fx, fy, cx, cy, skew, xi, alpha``
``pinhole_radtan`` ``fx, fy, cx, cy, skew, k1, k2, p1, p2, k3``
=================  ======================================================================

Exactness: everything is float64 and uses only ``+ - * /`` and ``sqrt`` (correctly rounded
on every IEEE device), in a fixed order; the incidence angle comes from :func:`atan2_basic`,
a series built from those operations, not from the device's ``atan2`` (whose last bit
differs between C libraries and CUDA). Kernels that call these functions are compiled with
``fuse_fp=False`` (no fused multiply-add), so a NumPy float64 transcription of the same
operations gives the same bits (``tests/test_descriptor.py`` holds one). Accuracy against the
host's float64 ``model.project``: within 1e-6 px (tested per family on dense rays).

References:
    D. Scaramuzza et al., IROS 2006 (``world2cam``; here the direct polynomial is solved by
    Newton instead of evaluating the fitted inverse polynomial); J. Kannala, S. S. Brandt,
    TPAMI 2006; C. Mei, P. Rives, ICRA 2007; B. Khomutenko et al., RA-L 2016; V. Usenko et
    al., 3DV 2018; D. C. Brown, 1966.
"""

from __future__ import annotations

import functools
import math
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
from ..errors import ParameterError
from .bearings import DeviceModel
from .bearings import _kmatrix as _k  # the K-matrix part, laid out alike for both maps

#: Newton steps of the OCamCalib radius solve, at most (it stops below 1e-9 px). From the
#: equidistant guess every real calibration here converges within 6.
OCAM_NEWTON_MAX_STEPS = wp.constant(wp.int32(12))
#: Terms of the arctangent series on |u| <= tan(pi / 8): the next term is below 4e-14.
ATAN_TERMS = wp.constant(wp.int32(16))

_D0 = wp.constant(wp.float64(0.0))
_D1 = wp.constant(wp.float64(1.0))
_D2 = wp.constant(wp.float64(2.0))
_HALF_PI = wp.constant(wp.float64(math.pi / 2.0))
_QUARTER_PI = wp.constant(wp.float64(math.pi / 4.0))
_PI = wp.constant(wp.float64(math.pi))
_TAN_PI_8 = wp.constant(wp.float64(math.tan(math.pi / 8.0)))
_NEWTON_TOL = wp.constant(wp.float64(1e-9))


@wp.func
def atan2_basic(y: wp.float64, x: wp.float64) -> wp.float64:
    """``atan2(y, x)`` from ``+ - * /`` only (within 1e-13 rad): the same bits everywhere.

    Reduction to ``t = min / max`` in [0, 1], then to ``|u| <= tan(pi / 8)`` with
    ``atan(t) = pi / 4 + atan((t - 1) / (t + 1))``, then the odd Taylor series in Horner form.
    """
    ax = wp.abs(x)
    ay = wp.abs(y)
    hi = wp.max(ax, ay)
    lo = wp.min(ax, ay)
    r = _D0
    if hi > _D0:
        t = lo / hi
        off = _D0
        u = t
        if t > _TAN_PI_8:
            u = (t - _D1) / (t + _D1)
            off = _QUARTER_PI
        u2 = u * u
        acc = _D0
        for k in range(ATAN_TERMS):
            n = ATAN_TERMS - 1 - k
            term = _D1 / wp.float64(2 * n + 1)
            if n % 2 == 1:
                term = -term
            acc = acc * u2 + term
        r = off + u * acc
        if ay > ax:
            r = _HALF_PI - r
        if x < _D0:
            r = _PI - r
        if y < _D0:
            r = -r
    return r


@wp.func
def _inside(params: wp.array(dtype=wp.float64), v: wp.vec3d) -> wp.float64:
    """1 where the ray's incidence is within the model's range (cos >= params[0]), else 0."""
    n = wp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    ok = _D0
    if n > _D0 and v[2] >= params[0] * n:
        ok = _D1
    return ok


@wp.func
def _kmatrix(params: wp.array(dtype=wp.float64), mx: wp.float64, my: wp.float64) -> wp.vec2d:
    """``K (mx, my, 1)``: params 1..5 are fx, fy, cx, cy, skew."""
    return wp.vec2d(params[1] * mx + params[5] * my + params[3], params[2] * my + params[4])


@wp.func
def _radtan(params: wp.array(dtype=wp.float64), at: int, x: wp.float64, y: wp.float64) -> wp.vec2d:
    """Brown's ``(k1, k2, p1, p2, k3)`` = params[at .. at+4] applied to a normalised point."""
    k1 = params[at]
    k2 = params[at + 1]
    p1 = params[at + 2]
    p2 = params[at + 3]
    k3 = params[at + 4]
    r2 = x * x + y * y
    radial = _D1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy2 = _D2 * x * y
    return wp.vec2d(
        x * radial + p1 * xy2 + p2 * (r2 + _D2 * x * x),
        y * radial + p1 * (r2 + _D2 * y * y) + p2 * xy2,
    )


@wp.func
def project_ocam(params: wp.array(dtype=wp.float64), v: wp.vec3d) -> wp.vec3d:
    """OCamCalib ``world2cam``: solve ``pol(rho) |(x, y)| = rho z`` (toolbox frame) by Newton."""
    xt = v[1]  # toolbox frame = (y, x, -z) of the OpenCV frame
    yt = v[0]
    zt = -v[2]
    n = wp.sqrt(xt * xt + yt * yt)
    npol = params.shape[0] - 7
    rho_max = params[6]
    # equidistant guess |a0| * incidence, then Newton on g(rho) = pol(rho) n - rho zt
    rho = wp.min(-params[7] * atan2_basic(n, -zt), rho_max)
    for _ in range(OCAM_NEWTON_MAX_STEPS):
        p = _D0
        dp = _D0
        for k in range(npol):
            dp = dp * rho + p
            p = p * rho + params[params.shape[0] - 1 - k]
        step = (p * n - rho * zt) / (dp * n - zt)
        rho = wp.clamp(rho - step, _D0, rho_max)
        if wp.abs(step) <= _NEWTON_TOL:
            break
    u = _D0
    w = _D0
    if n > _D0:
        u = xt * rho / n
        w = yt * rho / n
    row = params[3] * u + params[4] * w + params[1]
    col = params[5] * u + w + params[2]
    return wp.vec3d(col, row, _inside(params, v))


@wp.func
def project_equidistant(params: wp.array(dtype=wp.float64), v: wp.vec3d) -> wp.vec3d:
    """Equidistant fisheye: image radius ``f * theta``."""
    r = wp.sqrt(v[0] * v[0] + v[1] * v[1])
    s = _D0
    if r > _D0:
        s = params[1] * atan2_basic(r, v[2]) / r
    return wp.vec3d(params[2] + v[0] * s, params[3] + v[1] * s, _inside(params, v))


@wp.func
def project_kannala_brandt(params: wp.array(dtype=wp.float64), v: wp.vec3d) -> wp.vec3d:
    """Kannala-Brandt: ``theta_d = theta (1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8)``."""
    r = wp.sqrt(v[0] * v[0] + v[1] * v[1])
    s = _D0
    if r > _D0:
        th = atan2_basic(r, v[2])
        t2 = th * th
        td = th * (_D1 + t2 * (params[6] + t2 * (params[7] + t2 * (params[8] + t2 * params[9]))))
        s = td / r
    p = _kmatrix(params, v[0] * s, v[1] * s)
    return wp.vec3d(p[0], p[1], _inside(params, v))


@wp.func
def project_unified(params: wp.array(dtype=wp.float64), v: wp.vec3d) -> wp.vec3d:
    """Mei's unified model: ``(x, y) / (z + xi |v|)``, then radtan."""
    n = wp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    den = v[2] + params[11] * n
    ok = _inside(params, v)
    if not den > _D0:
        den = _D1
        ok = _D0
    m = _radtan(params, 6, v[0] / den, v[1] / den)
    p = _kmatrix(params, m[0], m[1])
    return wp.vec3d(p[0], p[1], ok)


@wp.func
def project_eucm(params: wp.array(dtype=wp.float64), v: wp.vec3d) -> wp.vec3d:
    """Extended unified model: ``(x, y) / (alpha d + (1 - alpha) z)``."""
    a = params[6]
    d = wp.sqrt(params[7] * (v[0] * v[0] + v[1] * v[1]) + v[2] * v[2])
    den = a * d + (_D1 - a) * v[2]
    ok = _inside(params, v)
    if not den > _D0:
        den = _D1
        ok = _D0
    p = _kmatrix(params, v[0] / den, v[1] / den)
    return wp.vec3d(p[0], p[1], ok)


@wp.func
def project_double_sphere(params: wp.array(dtype=wp.float64), v: wp.vec3d) -> wp.vec3d:
    """Double sphere: ``(x, y) / (alpha d2 + (1 - alpha)(xi d1 + z))``."""
    xi = params[6]
    a = params[7]
    d1 = wp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    zs = xi * d1 + v[2]
    d2 = wp.sqrt(v[0] * v[0] + v[1] * v[1] + zs * zs)
    den = a * d2 + (_D1 - a) * zs
    ok = _inside(params, v)
    if not den > _D0:
        den = _D1
        ok = _D0
    p = _kmatrix(params, v[0] / den, v[1] / den)
    return wp.vec3d(p[0], p[1], ok)


@wp.func
def project_pinhole_radtan(params: wp.array(dtype=wp.float64), v: wp.vec3d) -> wp.vec3d:
    """Pinhole with radtan: ``(x, y) / z``, then the distortion."""
    z = v[2]
    ok = _inside(params, v)
    if not z > _D0:
        z = _D1
        ok = _D0
    m = _radtan(params, 6, v[0] / z, v[1] / z)
    p = _kmatrix(params, m[0], m[1])
    return wp.vec3d(p[0], p[1], ok)


#: The device projection of each model family (``kind``).
PROJECTION_FUNCS: dict[str, Any] = {
    "ocam": project_ocam,
    "equidistant": project_equidistant,
    "kannala_brandt": project_kannala_brandt,
    "unified": project_unified,
    "eucm": project_eucm,
    "double_sphere": project_double_sphere,
    "pinhole_radtan": project_pinhole_radtan,
}


def projection_func(kind: str) -> Any:
    """The ``@wp.func`` projecting for ``kind`` (a compile-time constant of a kernel factory).

    Raises:
        ParameterError: ``kind`` is not a key of :data:`PROJECTION_FUNCS`.
    """
    try:
        return PROJECTION_FUNCS[kind]
    except KeyError:
        raise ParameterError(
            f"no device projection for kind {kind!r}; known: {sorted(PROJECTION_FUNCS)}"
        ) from None


# Host side: camera model -> DeviceModel (projection layout) ---------------------------------


_DESCRIBE: dict[type, tuple[str, Callable[[Any], list[float]]]] = {
    OCamModel: ("ocam", lambda m: [*m.center_rc, *m.affine, m.rho_max, *m.pol]),
    EquidistantModel: ("equidistant", lambda m: [m.f, *m.center_xy]),
    KannalaBrandtModel: ("kannala_brandt", lambda m: [*_k(m), *m.k]),
    UnifiedModel: ("unified", lambda m: [*_k(m), *m.dist, m.xi]),
    EUCMModel: ("eucm", lambda m: [*_k(m), m.alpha, m.beta]),
    DoubleSphereModel: ("double_sphere", lambda m: [*_k(m), m.xi, m.alpha]),
    PinholeRadtanModel: ("pinhole_radtan", lambda m: [*_k(m), *m.dist]),
}


def projection_model(model: CameraModel) -> DeviceModel | None:
    """The device projection description of ``model``, or None for an unknown class.

    Dispatch is on the exact class, as :func:`~spherefast_warp.kernels.bearings.device_model`
    does (a subclass may change the map).

    Example:
        >>> from spherefast_warp.camera import EquidistantModel
        >>> projection_model(EquidistantModel(150.0, (319.5, 239.5), (480, 640), 180.0)).kind
        'equidistant'
    """
    entry = _DESCRIBE.get(type(model))
    if entry is None:
        return None
    kind, describe = entry
    params = np.array([math.cos(model.max_incidence), *describe(model)], dtype=np.float64)
    params.setflags(write=False)
    return DeviceModel(kind, params)


@functools.cache
def project_kernel(kind: str) -> wp.Kernel:
    """Kernel ``(params float64 [P], rays vec3d [N], out vec3d [N])``: ``(x, y, ok)`` of each ray.

    Raises:
        ParameterError: unknown ``kind``.
    """
    project = projection_func(kind)

    @wp.kernel(module="unique", module_options={"fuse_fp": False, "enable_backward": False})
    def project_points(
        params: wp.array(dtype=wp.float64),
        rays: wp.array(dtype=wp.vec3d),
        out: wp.array(dtype=wp.vec3d),
    ):
        i = wp.tid()
        out[i] = project(params, rays[i])

    return project_points


def project_on_device(model: CameraModel, rays: Any, device: str) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``[N, 2]`` float64 and validity ``[N]`` of ``rays`` ``[N, 3]``, on ``device``.

    The device counterpart of ``model.project``, used by the tests.

    Raises:
        ParameterError: ``rays`` is not ``[N, 3]``, or the model has no device projection.
    """
    dm = projection_model(model)
    if dm is None:
        raise ParameterError(f"{type(model).__name__} has no device projection")
    v = np.ascontiguousarray(rays, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ParameterError(f"rays must have shape [N, 3], got {v.shape}")
    out = wp.zeros(v.shape[0], dtype=wp.vec3d, device=device)
    if v.shape[0]:
        wp.launch(
            project_kernel(dm.kind),
            dim=v.shape[0],
            inputs=[dm.to_warp(device), wp.array(v, dtype=wp.vec3d, device=device)],
            outputs=[out],
            device=device,
        )
    res = out.numpy().reshape(-1, 3)
    return res[:, :2].copy(), res[:, 2] > 0
