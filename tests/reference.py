"""A deliberately naive NumPy reference of ring sampling, segment test, score and NMS.

Used only by the tests: the Warp kernels must reproduce it exactly. It follows the
definitions (module docstrings of spherefast_warp.ring.layouts and kernels) literally, with Python
loops over ring points and arcs and no bit tricks.
"""

from __future__ import annotations

import numpy as np

from spherefast_warp.ring import RING_ANGLES, RingLUT, unpack_offsets


def _signed16(v: np.ndarray) -> np.ndarray:
    v = v.astype(np.int64) & 0xFFFF
    return np.where(v >= 0x8000, v - 0x10000, v)


def ring_offsets(lut: RingLUT) -> np.ndarray:
    """``[P, 16, 2]`` int64 fixed-point ring offsets of any stored layout (P = 1 if uniform).

    For the "affine" layout (3 words per pixel: t, m0 = (m00, m10), m1 = (m01, m11), int16
    halves in 1/256 px), point k is ``t + floor((m0 * C_k + m1 * S_k + 8192) / 16384)`` with
    ``C_k = round(16384 cos a_k)``, ``S_k = round(16384 sin a_k)`` (spherefast_warp.ring.fixed_point).
    """
    if lut.layout != "affine":
        return unpack_offsets(lut.packed).astype(np.int64)
    words = lut.packed.astype(np.int64)
    lo = [_signed16(words[:, i]) for i in range(3)]
    hi = [_signed16(words[:, i] >> 16) for i in range(3)]
    out = np.zeros((len(words), 16, 2), dtype=np.int64)
    for k in range(16):
        c = int(round(16384 * np.cos(RING_ANGLES[k])))
        s = int(round(16384 * np.sin(RING_ANGLES[k])))
        out[:, k, 0] = lo[0] + np.floor_divide(lo[1] * c + lo[2] * s + 8192, 16384)
        out[:, k, 1] = hi[0] + np.floor_divide(hi[1] * c + hi[2] * s + 8192, 16384)
    return out


def ring_samples(img: np.ndarray, lut: RingLUT) -> np.ndarray:
    """``[H, W, 16]`` int64 samples in 1/256 intensity units (0 where masked)."""
    h, w = img.shape
    q = ring_offsets(lut)  # [P, 16, 2]
    if lut.uniform:
        q = np.broadcast_to(q, (h * w, 16, 2))
    ys, xs = np.divmod(np.arange(h * w), w)
    out = np.zeros((h * w, 16), dtype=np.int64)
    m = lut.mask.ravel() != 0
    I = img.astype(np.int64)
    for k in range(16):
        dx, dy = q[:, k, 0], q[:, k, 1]
        x0 = xs + np.floor_divide(dx, 256)
        y0 = ys + np.floor_divide(dy, 256)
        fx, fy = np.mod(dx, 256), np.mod(dy, 256)
        x1 = np.minimum(x0 + 1, w - 1)
        y1 = np.minimum(y0 + 1, h - 1)
        x0c, y0c = np.clip(x0, 0, w - 1), np.clip(y0, 0, h - 1)
        x1c, y1c = np.clip(x1, 0, w - 1), np.clip(y1, 0, h - 1)
        acc = (
            (256 - fx) * (256 - fy) * I[y0c, x0c]
            + fx * (256 - fy) * I[y0c, x1c]
            + (256 - fx) * fy * I[y1c, x0c]
            + fx * fy * I[y1c, x1c]
        )
        out[:, k] = np.where(m, (acc + 128) // 256, 0)
    return out.reshape(h, w, 16)


def _longest_run(passing: list[bool]) -> int:
    if all(passing):
        return -1
    best_len, best_start = 0, 0
    for j in range(16):
        if passing[j] and not passing[(j - 1) % 16]:
            length = 0
            while length < 16 and passing[(j + length) % 16]:
                length += 1
            if length > best_len:
                best_len, best_start = length, j
    return 2 * best_start + best_len - 1


def fast_scores(img: np.ndarray, lut: RingLUT, threshold: int, n: int):
    """Score map (0 = no corner) and arc map (as the kernel defines them)."""
    h, w = img.shape
    s = ring_samples(img, lut)
    d = s - img.astype(np.int64)[:, :, None] * 256
    t = threshold * 256
    bright, dark = d > t, d < -t
    arcs_idx = [[(j + i) % 16 for i in range(n)] for j in range(16)]
    inside = lut.mask != 0
    corner = np.zeros((h, w), dtype=bool)
    for arc in arcs_idx:
        corner |= inside & (bright[:, :, arc].all(axis=2) | dark[:, :, arc].all(axis=2))
    best_b = np.max([d[:, :, arc].min(axis=2) for arc in arcs_idx], axis=0)
    best_d = np.max([(-d[:, :, arc]).min(axis=2) for arc in arcs_idx], axis=0)
    scores = np.where(corner, np.maximum(best_b, best_d), 0)
    arcs = np.full((h, w), -2, dtype=np.int64)
    for y, x in zip(*np.nonzero(corner)):
        passing = bright[y, x] if best_b[y, x] >= best_d[y, x] else dark[y, x]
        arcs[y, x] = _longest_run(list(passing))
    return scores, arcs


def _clamped_bilinear(img: np.ndarray, x: int, y: int, dx: int, dy: int) -> int:
    """Bilinear sample (1/256 units) at (x, y) + (dx, dy) / 256, reads clamped to the image."""
    h, w = img.shape
    x0, y0 = x + dx // 256, y + dy // 256
    fx, fy = dx % 256, dy % 256
    xa, xb = min(max(x0, 0), w - 1), min(max(x0 + 1, 0), w - 1)
    ya, yb = min(max(y0, 0), h - 1), min(max(y0 + 1, 0), h - 1)
    i = img.astype(np.int64)
    acc = (
        (256 - fx) * (256 - fy) * i[ya, xa]
        + fx * (256 - fy) * i[ya, xb]
        + (256 - fx) * fy * i[yb, xa]
        + fx * fy * i[yb, xb]
    )
    return int((acc + 128) // 256)


def edge_tensor(img: np.ndarray, lut: RingLUT, x: int, y: int) -> tuple[int, int, int]:
    """The edge test's tensor ``(A, B, C)`` at corner (x, y), as
    spherefast_warp.kernels.edge defines it: a 4 x 4 grid at ``(u e1 + v e2) / 4`` around
    the pixel, u, v in {-3, -1, 1, 3}, with ``e1 = (p4 - p12) / 2``, ``e2 = (p0 - p8) / 2``,
    all in 1/256 px and floored; samples in 1/4 grey level; gradients of the 2 x 2 cells."""
    h, w = img.shape
    q = ring_offsets(lut)
    p = q[0] if lut.uniform else q[y * w + x]
    p = [(int(a), int(b)) for a, b in p]
    e1 = (p[4][0] - p[12][0], p[4][1] - p[12][1])
    e2 = (p[0][0] - p[8][0], p[0][1] - p[8][1])
    s = np.zeros((4, 4), dtype=np.int64)
    for j, v in enumerate((-3, -1, 1, 3)):
        for i, u in enumerate((-3, -1, 1, 3)):
            dx = (e1[0] * u + e2[0] * v) // 8
            dy = (e1[1] * u + e2[1] * v) // 8
            s[j, i] = _clamped_bilinear(img, x, y, dx, dy) // 64
    a = b = cc = 0
    for j in range(3):
        for i in range(3):
            gu = int(s[j, i + 1] - s[j, i] + s[j + 1, i + 1] - s[j + 1, i])
            gv = int(s[j + 1, i] - s[j, i] + s[j + 1, i + 1] - s[j, i + 1])
            a, b, cc = a + gu * gu, b + gu * gv, cc + gv * gv
    return a, b, cc


def edge_ratio(tensor: tuple[int, int, int]) -> float:
    """Eigenvalue ratio ``l_min / l_max`` of a tensor ``(A, B, C)`` (1 when it is 0)."""
    a, b, c = tensor
    tr = a + c
    if tr == 0:
        return 1.0
    disc = np.sqrt(max((a - c) ** 2 + 4 * b * b, 0))
    return float((tr - disc) / (tr + disc))


def edge_keeps(img: np.ndarray, lut: RingLUT, x: int, y: int, edge: float) -> bool:
    """The edge test's decision: ``4 * 1024 * det >= K * trace^2`` with ``K`` the ratio
    ``edge`` as ``round(1024 * 4 edge / (1 + edge)^2)`` (Python integers: no overflow)."""
    k = int(round(1024 * 4 * edge / (1 + edge) ** 2))
    if k == 0:
        return True
    a, b, c = edge_tensor(img, lut, x, y)
    return 4 * 1024 * (a * c - b * b) >= k * (a + c) ** 2


def detect(
    img: np.ndarray,
    lut: RingLUT,
    threshold: int,
    n: int,
    nonmax: bool = True,
    apex_shift: float = 0.0,
    edge: float = 0.0,
):
    """Reference keypoints: ``(pixels [N, 2] int, xy [N, 2] float, score_fp [N])``, sorted.

    ``edge`` > 0 drops the NMS survivors that fail the edge test (:func:`edge_keeps`).
    """
    scores, arcs = fast_scores(img, lut, threshold, n)
    h, w = img.shape
    keep = []
    for y, x in zip(*np.nonzero(scores)):
        s = scores[y, x]
        if nonmax:
            nb = scores[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2].copy()
            nb[y - max(y - 1, 0), x - max(x - 1, 0)] = -1
            if (nb >= s).any():
                continue
        if edge and not edge_keeps(img, lut, int(x), int(y), edge):
            continue
        keep.append((x, y, s))
    keep.sort(key=lambda r: (-r[2], r[1], r[0]))
    q = ring_offsets(lut) / 256.0
    pixels = np.array([(x, y) for x, y, _ in keep], dtype=np.int64).reshape(-1, 2)
    xy = pixels.astype(np.float64)
    for i, (x, y, _) in enumerate(keep):
        arc = arcs[y, x]
        if apex_shift and arc >= 0:
            ring = q[0] if lut.uniform else q[y * w + x]
            k0 = (arc // 2) % 16
            k1 = (k0 + 1) % 16 if arc % 2 else k0
            xy[i] += apex_shift * 0.5 * (ring[k0] + ring[k1])
    return pixels, xy, np.array([s for _, _, s in keep], dtype=np.int64)
