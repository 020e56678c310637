"""A deliberately naive NumPy reference of the sphere descriptor (tests only).

It follows spherefast_warp/kernels/descriptor.py and kernels/projection.py operation for
operation in float64 (NumPy's elementwise + - * / sqrt are IEEE-rounded and never fused),
with integer box sums from a plain int64 integral image, so that the Warp kernels must
reproduce it bit for bit. Vectorised over keypoints, looping over samples.
"""

from __future__ import annotations

import math

import numpy as np

TAN_PI_8 = math.tan(math.pi / 8.0)


def atan2_basic(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    y = np.asarray(y, np.float64)
    x = np.asarray(x, np.float64)
    ax, ay = np.abs(x), np.abs(y)
    hi, lo = np.maximum(ax, ay), np.minimum(ax, ay)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = lo / hi
        big = t > TAN_PI_8
        u = np.where(big, (t - 1.0) / (t + 1.0), t)
    off = np.where(big, math.pi / 4.0, 0.0)
    u2 = u * u
    acc = np.zeros_like(u)
    for k in range(16):
        n = 15 - k
        term = 1.0 / float(2 * n + 1)
        if n % 2 == 1:
            term = -term
        acc = acc * u2 + term
    r = off + u * acc
    r = np.where(ay > ax, math.pi / 2.0 - r, r)
    r = np.where(x < 0.0, math.pi - r, r)
    r = np.where(y < 0.0, -r, r)
    return np.where(hi > 0.0, r, 0.0)


def _inside(p: np.ndarray, x, y, z) -> np.ndarray:
    n = np.sqrt(x * x + y * y + z * z)
    return (n > 0.0) & (z >= p[0] * n)


def project(kind: str, p: np.ndarray, x, y, z) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(px, py, ok) of rays (x, y, z) for the projection layout ``p`` of ``kind``."""
    with np.errstate(invalid="ignore", divide="ignore"):
        if kind == "equidistant":
            r = np.sqrt(x * x + y * y)
            s = np.where(r > 0.0, p[1] * atan2_basic(r, z) / r, 0.0)
            return p[2] + x * s, p[3] + y * s, _inside(p, x, y, z)
        if kind == "kannala_brandt":
            r = np.sqrt(x * x + y * y)
            th = atan2_basic(r, z)
            t2 = th * th
            td = th * (1.0 + t2 * (p[6] + t2 * (p[7] + t2 * (p[8] + t2 * p[9]))))
            s = np.where(r > 0.0, td / r, 0.0)
            mx, my = x * s, y * s
            return p[1] * mx + p[5] * my + p[3], p[2] * my + p[4], _inside(p, x, y, z)
        if kind == "ocam":
            return _ocam(p, x, y, z)
    raise NotImplementedError(kind)


def _ocam(p, x, y, z):
    xt, yt, zt = y, x, -z
    n = np.sqrt(xt * xt + yt * yt)
    npol = p.shape[0] - 7
    rho_max = p[6]
    rho = np.minimum(-p[7] * atan2_basic(n, -zt), rho_max)
    active = np.ones(rho.shape, bool)
    for _ in range(12):
        pv = np.zeros_like(rho)
        dp = np.zeros_like(rho)
        for k in range(npol):
            dp = dp * rho + pv
            pv = pv * rho + p[p.shape[0] - 1 - k]
        step = (pv * n - rho * zt) / (dp * n - zt)
        new = np.minimum(np.maximum(rho - step, 0.0), rho_max)
        rho = np.where(active, new, rho)
        active &= ~(np.abs(step) <= 1e-9)
        if not active.any():
            break
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(n > 0.0, xt * rho / n, 0.0)
        w = np.where(n > 0.0, yt * rho / n, 0.0)
    row = p[3] * u + p[4] * w + p[1]
    col = p[5] * u + w + p[2]
    return col, row, _inside(p, x, y, z)


def integral(img: np.ndarray) -> np.ndarray:
    s = np.zeros((img.shape[0] + 1, img.shape[1] + 1), np.int64)
    s[1:, 1:] = img.astype(np.int64).cumsum(0).cumsum(1)
    return s


def _quad(m: np.ndarray) -> np.ndarray:
    """``m[..., a + 1, c + 1]`` values -> coefficients ``[..., k, l]`` (kernel's order)."""
    g = np.empty_like(m)
    for col in range(3):
        g[..., 0, col] = m[..., 1, col]
        g[..., 1, col] = (m[..., 2, col] - m[..., 0, col]) * 0.5
        g[..., 2, col] = (m[..., 2, col] + m[..., 0, col]) * 0.5 - m[..., 1, col]
    out = np.empty_like(m)
    for k in range(3):
        gm, g0, gp = g[..., k, 0], g[..., k, 1], g[..., k, 2]
        out[..., k, 0] = g0
        out[..., k, 1] = (gp - gm) * 0.5
        out[..., k, 2] = (gp + gm) * 0.5 - g0
    return out


def _eval(m: np.ndarray, a, c) -> np.ndarray:
    return (
        m[:, 0, 0]
        + c * (m[:, 0, 1] + c * m[:, 0, 2])
        + a * (m[:, 1, 0] + c * m[:, 1, 1] + a * m[:, 2, 0])
    )


def _nearest(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.trunc(v + 0.5).astype(np.int64)


def describe(
    kind: str,
    params: np.ndarray,
    image: np.ndarray,
    bearings: np.ndarray,
    radius: np.ndarray,
    pattern: np.ndarray,
    box_frac: float,
    mask: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """keep, descriptors, angles, image_angles, box of the keypoints at ``bearings``."""
    hh, w = image.shape
    n = bearings.shape[0]
    b = bearings.astype(np.float32).astype(np.float64)
    bx, by, bz = b[:, 0], b[:, 1], b[:, 2].copy()
    good = np.ones(n, bool)
    back = ~(1.0 + bz > 1e-9)
    good &= ~back
    bz[back] = 0.0
    inv = 1.0 / (1.0 + bz)
    e1 = (1.0 - bx * bx * inv, -(bx * by * inv), -bx)
    e2 = (-(bx * by * inv), 1.0 - by * by * inv, -by)
    px = np.empty((n, 3, 3))
    py = np.empty((n, 3, 3))
    for j in range(3):
        for k in range(3):
            sa = float(j - 1) * radius
            sc = float(k - 1) * radius
            v = [(bx, by, bz)[d] + sa * e1[d] + sc * e2[d] for d in range(3)]
            x, y, ok = project(kind, params, *v)
            px[:, j, k], py[:, j, k] = x, y
            good &= ok
    mx, my = _quad(px), _quad(py)
    det = mx[:, 1, 0] * my[:, 0, 1] - mx[:, 0, 1] * my[:, 1, 0]
    rpx = np.sqrt(np.abs(det))
    small = rpx < 1e6
    good &= small
    h = np.where(small, _nearest(np.where(small, box_frac * rpx, 0.0)), 0)
    lo = (h + 1).astype(np.float64)
    hix = (w - 2 - h).astype(np.float64)
    hiy = (hh - 2 - h).astype(np.float64)
    for j in range(3):
        for k in range(3):
            x, y = px[:, j, k], py[:, j, k]
            with np.errstate(invalid="ignore"):
                inside = (x >= lo) & (x <= hix) & (y >= lo) & (y <= hiy)
            good &= inside
            if mask is not None:
                xi = np.where(inside, _nearest(np.where(inside, x, 0.0)), 0)
                yi = np.where(inside, _nearest(np.where(inside, y, 0.0)), 0)
                good &= ~inside | (mask[yi, xi] != 0)
    s = integral(image)
    idx = np.flatnonzero(good)
    mxk, myk, hk = mx[idx], my[idx], h[idx]

    def sample(a, c):
        xs = np.clip(_nearest(_eval(mxk, a, c)), hk, w - 1 - hk)
        ys = np.clip(_nearest(_eval(myk, a, c)), hk, hh - 1 - hk)
        x0, y0, x1, y1 = xs - hk, ys - hk, xs + hk + 1, ys + hk + 1
        return s[y1, x1] - s[y0, x1] - s[y1, x0] + s[y0, x0]

    m10 = np.zeros(idx.size, np.int64)
    m01 = np.zeros(idx.size, np.int64)
    grid = 6
    for row in range(2 * grid + 1):
        dy = row - grid
        half = 0
        while (half + 1) * (half + 1) + dy * dy <= grid * grid:
            half += 1
        c = float(dy) / float(grid)
        for dx in range(-half, half + 1):
            total = sample(float(dx) / float(grid), c)
            m10 += dx * total
            m01 += dy * total
    f10, f01 = m10.astype(np.float64), m01.astype(np.float64)
    norm = np.sqrt(f10 * f10 + f01 * f01)
    with np.errstate(invalid="ignore", divide="ignore"):
        cs = np.where(norm > 0.0, f10 / norm, 1.0)
        sn = np.where(norm > 0.0, f01 / norm, 0.0)
    cu, su = cs / 127.0, sn / 127.0
    bits = np.zeros((idx.size, 256), bool)
    for k, (u1, v1, u2, v2) in enumerate(pattern.astype(np.float64)):
        t1 = sample(cu * u1 - su * v1, su * u1 + cu * v1)
        t2 = sample(cu * u2 - su * v2, su * u2 + cu * v2)
        bits[:, k] = t1 < t2
    desc = np.zeros((n, 32), np.uint8)
    desc[idx] = np.packbits(bits.reshape(-1, 32, 8), axis=2, bitorder="little")[..., 0]
    angles = np.zeros(n, np.float32)
    angles[idx] = atan2_basic(f01, f10).astype(np.float32)
    dxi = mxk[:, 1, 0] * cs + mxk[:, 0, 1] * sn
    dyi = myk[:, 1, 0] * cs + myk[:, 0, 1] * sn
    deg = atan2_basic(dyi, dxi) * (180.0 / math.pi)
    deg = np.where(deg < 0.0, deg + 360.0, deg)
    image_angles = np.full(n, -1.0, np.float32)
    image_angles[idx] = deg.astype(np.float32)
    return {
        "keep": good,
        "descriptors": desc,
        "angles": angles,
        "image_angles": image_angles,
        "box": h.astype(np.int32),
    }
