"""The CPU pre-filter: a conservative compass test on 2x2 min/max images (host, OpenCV).

A bilinear ring sample is a convex combination of its 2x2 source pixels, so it lies
between their minimum and maximum; in the kernels' fixed point ``256 * min <= s <= 256 *
max`` exactly (:func:`~spherefast_warp.kernels.sampling.ring_sample`). A ring point can
therefore only be brighter than ``c + t`` where the maximum of its source pixels is, and
darker than ``c - t`` where their minimum is. Per frame :func:`cv2.dilate` /
:func:`cv2.erode` give those maxima and minima for every pixel at once (SIMD), and the
compass test of Rosten's FAST becomes a handful of whole-image comparisons: an arc of
``n`` contiguous points (of 16) holds ``n // 4`` adjacent points of the compass 0, 4, 8,
12. A pixel that fails cannot be a corner; the exact bilinear test
(:func:`~spherefast_warp.kernels.fast.candidate_score_kernel`) runs on the rest only,
so the corners are bit-identical to the per-pixel kernel's.

Rings whose sample positions vary per pixel (affine, radial, exact layouts) use, for
each compass point, the box of source pixels that covers that point's integer position
over the whole image (bounded once per ring by
:func:`~spherefast_warp.kernels.corner_list.floor_bounds_kernel`): still conservative,
only weaker. "Adjacent" needs no per-pixel logic either: over the 4-cycle of compass
values ``a, b, c, d``, the best pair ``max(min(a, b), min(b, c), min(c, d), min(d, a))``
is ``min(max(a, c), max(b, d))``, the best triple is the second smallest value and the
best quadruple the smallest (the dark test takes the mirror images).

References: E. Rosten and T. Drummond, "Machine learning for high-speed corner
detection", ECCV 2006 (the compass pre-test).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import warp as wp

from .kernels.corner_list import floor_bounds_kernel
from .kernels.sampling import RingTable
from .ring import RingLUT

#: The compass points of the 16-point ring, in ring order.
COMPASS = (0, 4, 8, 12)
_BIG = 1 << 20


@dataclass(frozen=True)
class _Box:
    """The source pixels of one compass point: offsets ``dx .. dx + kw - 1`` (columns)
    and ``dy .. dy + kh - 1`` (rows) from the tested pixel, for every tested pixel."""

    dx: int
    dy: int
    kw: int
    kh: int


def ring_floor_bounds(lut: RingLUT, ring: RingTable, layout: str) -> np.ndarray:
    """``[16, 4]`` int (min dx, max dx, min dy, max dy) of each ring point's integer sample
    position over the tested pixels of ``lut`` (``ring``: its CPU device table).

    Raises:
        ValueError: the table tests no pixel.
    """
    h, w = lut.size_hw
    if not lut.mask.any():
        raise ValueError("the ring table tests no pixel")
    if layout == "uniform":
        q = lut.offsets_q()[0] >> 8
        return np.stack([q[:, 0], q[:, 0], q[:, 1], q[:, 1]], axis=1)
    rows = np.empty((h, 16, 4), dtype=np.int32)
    rows[..., 0::2] = _BIG
    rows[..., 1::2] = -_BIG
    bounds = wp.array(rows, dtype=wp.int32, device="cpu")
    mask = wp.array(lut.mask, dtype=wp.uint8, device="cpu")
    wp.launch(floor_bounds_kernel(layout), dim=h, inputs=[mask, ring, bounds], device="cpu")
    b = bounds.numpy()
    return np.stack(
        [b[..., 0].min(0), b[..., 1].max(0), b[..., 2].min(0), b[..., 3].max(0)], axis=1
    )


class CompassPrefilter:
    """The conservative compass test of one ring table, on the host.

    Args:
        lut: the ring table (its mask is applied to the candidates).
        bounds: :func:`ring_floor_bounds` of the table.

    Example:
        >>> import numpy as np
        >>> from spherefast_warp import EquidistantModel, build_lut
        >>> cam = EquidistantModel.from_fov(190.0, size_hw=(60, 80))
        >>> lut = build_lut(cam, ring="planar", rc=3.0, cache=False)
        >>> pre = CompassPrefilter(lut, ring_floor_bounds(lut, None, "uniform"))
        >>> img = np.zeros((60, 80), np.uint8); img[20:40, 30:50] = 200
        >>> out = np.zeros((60, 80), np.uint8)
        >>> pre.candidates(img, out, 0, 60, threshold=40, n=9)
        >>> bool(out[20, 30]), bool(out[5, 5])
        (True, False)
    """

    def __init__(self, lut: RingLUT, bounds: np.ndarray) -> None:
        h, w = lut.size_hw
        self.size_hw = (h, w)
        self.boxes = [
            _Box(
                int(bounds[k, 0]),
                int(bounds[k, 2]),
                int(bounds[k, 1] - bounds[k, 0]) + 2,
                int(bounds[k, 3] - bounds[k, 2]) + 2,
            )
            for k in COMPASS
        ]
        self.kernels = {(b.kh, b.kw): np.ones((b.kh, b.kw), np.uint8) for b in self.boxes}
        # rows / columns of pixels whose every compass box starts inside the image
        self.top = max(0, -min(b.dy for b in self.boxes))
        self.bottom = max(0, max(b.dy for b in self.boxes))
        self.left = max(0, -min(b.dx for b in self.boxes))
        self.right = max(0, max(b.dx for b in self.boxes))
        self.mask255 = np.where(lut.mask != 0, 255, 0).astype(np.uint8)

    def candidates(
        self,
        img: np.ndarray,
        out: np.ndarray,
        row0: int,
        row1: int,
        *,
        threshold: int,
        n: int,
        frame_mask: np.ndarray | None = None,
    ) -> None:
        """Write rows ``row0 .. row1 - 1`` of ``out`` (``[H, W]`` uint8, may be a view):
        non-zero where a pixel is tested and may be a corner, 0 where it cannot be one."""
        h, w = self.size_hw
        band = out[row0:row1]
        ya, yb = max(row0, self.top), min(row1, h - self.bottom)
        xa, xb = self.left, w - self.right
        if ya < yb and xa < xb:
            band[: ya - row0].fill(255)
            band[yb - row0 :].fill(255)
            band[:, :xa].fill(255)
            band[:, xb:].fill(255)
            self._compass(img, band[ya - row0 : yb - row0, xa:xb], ya, yb, xa, xb, threshold, n)
        else:
            band.fill(255)
        cv2.bitwise_and(band, self.mask255[row0:row1], dst=band)
        if frame_mask is not None:
            cv2.min(band, frame_mask[row0:row1], dst=band)

    def _compass(
        self,
        img: np.ndarray,
        out: np.ndarray,
        ya: int,
        yb: int,
        xa: int,
        xb: int,
        threshold: int,
        n: int,
    ) -> None:
        h = self.size_hw[0]
        src0 = ya + min(b.dy for b in self.boxes)
        src1 = min(h, yb + max(b.dy + b.kh for b in self.boxes))
        src = img[src0:src1]
        hi_img = {key: cv2.dilate(src, k, anchor=(0, 0)) for key, k in self.kernels.items()}
        lo_img = {key: cv2.erode(src, k, anchor=(0, 0)) for key, k in self.kernels.items()}

        def view(images: dict, b: _Box) -> np.ndarray:
            r = ya + b.dy - src0
            return images[(b.kh, b.kw)][r : r + yb - ya, xa + b.dx : xb + b.dx]

        v = [view(hi_img, b) for b in self.boxes]
        u = [view(lo_img, b) for b in self.boxes]
        c = img[ya:yb, xa:xb]
        need = n // 4
        if need == 2:
            bright = cv2.min(cv2.max(v[0], v[2]), cv2.max(v[1], v[3]))
            dark = cv2.max(cv2.min(u[0], u[2]), cv2.min(u[1], u[3]))
        elif need == 3:
            bright = _second(v, cv2.min, cv2.max)
            dark = _second(u, cv2.max, cv2.min)
        else:
            bright = cv2.min(cv2.min(v[0], v[1]), cv2.min(v[2], v[3]))
            dark = cv2.max(cv2.max(u[0], u[1]), cv2.max(u[2], u[3]))
        cv2.compare(bright, cv2.add(c, threshold), cv2.CMP_GT, dst=bright)
        cv2.compare(dark, cv2.subtract(c, threshold), cv2.CMP_LT, dst=dark)
        cv2.bitwise_or(bright, dark, dst=out)


def _second(x: list[np.ndarray], low, high) -> np.ndarray:
    """The second ``low``-est of four images (``low=cv2.min``: the second smallest)."""
    lo1, hi1 = low(x[0], x[1]), high(x[0], x[1])
    lo2, hi2 = low(x[2], x[3]), high(x[2], x[3])
    return low(high(lo1, lo2), low(hi1, hi2))
