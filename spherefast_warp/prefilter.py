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


class Scratch:
    """One row band's buffers for :meth:`CompassPrefilter.candidates` (no allocation per
    frame). ``hi2`` / ``lo2`` are full-size 2x2 max / min images of which the band fills
    the rows it needs (the CPU score kernel reads them too); ``boxes`` the same for any
    larger compass box; ``tmp`` the temporaries of the compass test."""

    def __init__(self, pre: CompassPrefilter, row0: int, row1: int) -> None:
        h, w = pre.size_hw
        self.hi2 = np.zeros((h, w), np.uint8)
        self.lo2 = np.zeros((h, w), np.uint8)
        self.boxes = {
            key: (np.zeros((h, w), np.uint8), np.zeros((h, w), np.uint8))
            for key in pre.kernels
            if key != (2, 2)
        }
        self.tmp = np.zeros((8, max(row1 - row0, 1), w), np.uint8)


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
        >>> pre.candidates(img, out, 0, 60, pre.scratch(0, 60), threshold=40, n=9)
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
        self.kernels[(2, 2)] = np.ones((2, 2), np.uint8)
        # rows / columns of pixels whose every compass box starts inside the image
        self.top = max(0, -min(b.dy for b in self.boxes))
        self.bottom = max(0, max(b.dy for b in self.boxes))
        self.left = max(0, -min(b.dx for b in self.boxes))
        self.right = max(0, max(b.dx for b in self.boxes))
        # source rows a band's images need above / below it (any box, any ring point)
        self.up = max(0, -int(bounds[:, 2].min()), -min(b.dy for b in self.boxes))
        self.down = max(int(bounds[:, 3].max()) + 2, max(b.dy + b.kh for b in self.boxes))
        self.mask255 = np.where(lut.mask != 0, 255, 0).astype(np.uint8)

    def scratch(self, row0: int, row1: int) -> Scratch:
        """Buffers for :meth:`candidates` on rows ``row0 .. row1 - 1``."""
        return Scratch(self, row0, row1)

    def candidates(
        self,
        img: np.ndarray,
        out: np.ndarray,
        row0: int,
        row1: int,
        scratch: Scratch,
        *,
        threshold: int,
        n: int,
        frame_mask: np.ndarray | None = None,
    ) -> None:
        """Write rows ``row0 .. row1 - 1`` of ``out`` (``[H, W]`` uint8, may be a view):
        non-zero where a pixel is tested and may be a corner, 0 where it cannot be one.
        Also fills the rows of ``scratch.hi2`` / ``lo2`` that the band's ring points read."""
        h, w = self.size_hw
        a, b = max(0, row0 - self.up), min(h, row1 + self.down)
        src = img[a:b]
        cv2.dilate(src, self.kernels[(2, 2)], dst=scratch.hi2[a:b], anchor=(0, 0))
        cv2.erode(src, self.kernels[(2, 2)], dst=scratch.lo2[a:b], anchor=(0, 0))
        for key, (hi, lo) in scratch.boxes.items():
            cv2.dilate(src, self.kernels[key], dst=hi[a:b], anchor=(0, 0))
            cv2.erode(src, self.kernels[key], dst=lo[a:b], anchor=(0, 0))
        band = out[row0:row1]
        ya, yb = max(row0, self.top), min(row1, h - self.bottom)
        xa, xb = self.left, w - self.right
        if ya < yb and xa < xb:
            band[: ya - row0].fill(255)
            band[yb - row0 :].fill(255)
            band[:, :xa].fill(255)
            band[:, xb:].fill(255)
            inner = band[ya - row0 : yb - row0, xa:xb]
            self._compass(img, inner, scratch, ya, yb, xa, xb, threshold, n)
        else:
            band.fill(255)
        cv2.bitwise_and(band, self.mask255[row0:row1], dst=band)
        if frame_mask is not None:
            cv2.min(band, frame_mask[row0:row1], dst=band)

    def _compass(
        self,
        img: np.ndarray,
        out: np.ndarray,
        scratch: Scratch,
        ya: int,
        yb: int,
        xa: int,
        xb: int,
        threshold: int,
        n: int,
    ) -> None:
        def view(b: _Box, hi: bool) -> np.ndarray:
            key = (b.kh, b.kw)
            pair = (scratch.hi2, scratch.lo2) if key == (2, 2) else scratch.boxes[key]
            return pair[0 if hi else 1][ya + b.dy : yb + b.dy, xa + b.dx : xb + b.dx]

        v = [view(b, True) for b in self.boxes]
        u = [view(b, False) for b in self.boxes]
        t = [m[: yb - ya, : xb - xa] for m in scratch.tmp]
        need = n // 4
        if need == 2:
            bright = _best_pair(v, cv2.min, cv2.max, t[0], t[1])
            dark = _best_pair(u, cv2.max, cv2.min, t[2], t[3])
        elif need == 3:
            bright = _second(v, cv2.min, cv2.max, t[0:4])
            dark = _second(u, cv2.max, cv2.min, t[4:8])
        else:
            bright = _best_all(v, cv2.min, t[0])
            dark = _best_all(u, cv2.max, t[2])
        c = img[ya:yb, xa:xb]
        cv2.compare(bright, cv2.add(c, threshold, dst=t[6]), cv2.CMP_GT, dst=bright)
        cv2.compare(dark, cv2.subtract(c, threshold, dst=t[7]), cv2.CMP_LT, dst=dark)
        cv2.bitwise_or(bright, dark, dst=out)


def _best_pair(x: list[np.ndarray], low, high, t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
    """``max(low(x0, x1), low(x1, x2), low(x2, x3), low(x3, x0))`` (``low=cv2.min``):
    the best of the four adjacent pairs of the compass cycle, as ``low(high(x0, x2),
    high(x1, x3))``."""
    high(x[0], x[2], dst=t0)
    high(x[1], x[3], dst=t1)
    return low(t0, t1, dst=t0)


def _second(x: list[np.ndarray], low, high, t: list[np.ndarray]) -> np.ndarray:
    """The second ``low``-est of four images (``low=cv2.min``: the second smallest), the
    best of the compass cycle's four triples."""
    low(x[0], x[1], dst=t[0])
    high(x[0], x[1], dst=t[1])
    low(x[2], x[3], dst=t[2])
    high(x[2], x[3], dst=t[3])
    high(t[0], t[2], dst=t[0])
    low(t[1], t[3], dst=t[1])
    return low(t[0], t[1], dst=t[0])


def _best_all(x: list[np.ndarray], low, t0: np.ndarray) -> np.ndarray:
    """``low`` of all four images (the only compass quadruple)."""
    low(x[0], x[1], dst=t0)
    low(t0, x[2], dst=t0)
    return low(t0, x[3], dst=t0)
