"""The CPU pre-filter: a conservative FAST test on 2x2 min/max images (host, OpenCV).

A bilinear ring sample is a convex combination of its 2x2 source pixels, so it lies
between their minimum and maximum; in the kernels' fixed point ``256 * min <= s <= 256 *
max`` exactly (:func:`~spherefast_warp.kernels.sampling.ring_sample`). A ring point can
therefore only be brighter than ``c + t`` where the maximum of its source pixels is, and
darker than ``c - t`` where their minimum is. Per frame :func:`cv2.dilate` /
:func:`cv2.erode` give those maxima and minima for every pixel at once (SIMD), and a
necessary condition for a corner becomes a few dozen whole-image min / max / compare
operations: an arc of ``n`` contiguous points (of 16) covers ``n // 2`` contiguous even
points and ``n // 4`` adjacent compass points (0, 4, 8, 12), each of which must then be
possibly bright (or each possibly dark). A pixel that fails cannot be a corner; the
exact bilinear test (:func:`~spherefast_warp.kernels.fast.candidate_score_kernel`) runs
on the rest only, so the corners are bit-identical to the per-pixel kernel's.

"Contiguous" needs no per-pixel logic: over a cycle of values, the best window of ``m``
(the largest window minimum) is a min / max network, e.g. for the 4-cycle ``a, b, c, d``
the best pair ``max(min(a, b), min(b, c), min(c, d), min(d, a))`` is ``min(max(a, c),
max(b, d))``, the best triple the second smallest value (:func:`best_window`).

A uniform ring tests its 8 even points: their source pixels sit at one offset for every
pixel, so each point is a shifted view of the 2x2 images. Rings whose sample positions
vary per pixel (affine, radial, exact layouts) test the 4 compass points on the box of
source pixels that covers each point's integer positions over the whole image (bounded
once per ring by :func:`~spherefast_warp.kernels.corner_list.floor_bounds_kernel`):
still conservative, only weaker; the even points on such boxes would cost more than
they save.

References: E. Rosten and T. Drummond, "Machine learning for high-speed corner
detection", ECCV 2006 (the compass pre-test).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import warp as wp

from .errors import ParameterError
from .kernels.corner_list import floor_bounds_kernel
from .kernels.sampling import RingTable
from .ring import RingLUT

#: The compass points and the even points of the 16-point ring, in ring order.
COMPASS = (0, 4, 8, 12)
EVEN = (0, 2, 4, 6, 8, 10, 12, 14)
_BIG = 1 << 20
#: Pixels per strip of a band that the host test works on (its images stay in cache).
STRIP_PIXELS = 1 << 16

MinMax = Callable[..., np.ndarray]


@dataclass(frozen=True)
class _Box:
    """The source pixels of one ring point: offsets ``dx .. dx + kw - 1`` (columns)
    and ``dy .. dy + kh - 1`` (rows) from the tested pixel, for every tested pixel."""

    dx: int
    dy: int
    kw: int
    kh: int


def ring_floor_bounds(lut: RingLUT, ring: RingTable | None, layout: str) -> np.ndarray:
    """``[16, 4]`` int (min dx, max dx, min dy, max dy) of each ring point's integer sample
    position over the tested pixels of ``lut`` (``ring``: its table on the CPU device; not
    used for the uniform layout).

    Raises:
        ParameterError: the table tests no pixel.
    """
    h = lut.size_hw[0]
    if not lut.mask.any():
        raise ParameterError("the ring table tests no pixel: nothing to bound")
    if layout == "uniform":
        q = lut.offsets_q()[0] >> 8
        return np.stack([q[:, 0], q[:, 0], q[:, 1], q[:, 1]], axis=1)
    rows = np.empty((h, 16, 4), dtype=np.int32)
    rows[..., 0::2] = _BIG
    rows[..., 1::2] = -_BIG
    bounds: wp.array = wp.array(rows, dtype=wp.int32, device="cpu")
    mask: wp.array = wp.array(lut.mask, dtype=wp.uint8, device="cpu")
    wp.launch(floor_bounds_kernel(layout), dim=h, inputs=[mask, ring, bounds], device="cpu")
    b = bounds.numpy()
    return np.stack(
        [b[..., 0].min(0), b[..., 1].max(0), b[..., 2].min(0), b[..., 3].max(0)], axis=1
    )


class Scratch:
    """One row band's buffers for :meth:`RingPrefilter.candidates` (nothing is allocated
    per frame once a frame has run): the strip as a two-channel image ``(c, 255 - c)``,
    its max image per box size (so channel 1 is ``255 -`` the min image), and the planes
    of the min / max network's intermediate images."""

    def __init__(self, pre: RingPrefilter, row0: int, row1: int) -> None:
        w = pre.size_hw[1]
        rows = min(row1 - row0, pre.strip) + pre.up + pre.down
        self.pair = np.zeros((rows, w, 2), np.uint8)
        self.inverse = np.zeros((rows, w), np.uint8)
        self.images = {key: np.zeros((rows, w, 2), np.uint8) for key in pre.kernels}
        self.plane_shape = (min(row1 - row0, pre.strip), w, 2)
        self.planes: list[np.ndarray] = []


class _Pool:
    """Hands out scratch planes cropped to one test's shape; ``give`` returns them."""

    def __init__(self, scratch: Scratch, shape: tuple[int, int]) -> None:
        self.scratch = scratch
        self.shape = shape
        self.free = list(range(len(scratch.planes)))
        self.index: dict[int, int] = {}

    def take(self) -> np.ndarray:
        if not self.free:
            self.scratch.planes.append(np.zeros(self.scratch.plane_shape, np.uint8))
            self.free.append(len(self.scratch.planes) - 1)
        i = self.free.pop()
        plane = self.scratch.planes[i][: self.shape[0], : self.shape[1]]
        self.index[id(plane)] = i
        return plane

    def give(self, *planes: np.ndarray) -> None:
        for plane in planes:
            self.free.append(self.index.pop(id(plane)))


def best_window(x: list[np.ndarray], m: int, low: MinMax, high: MinMax, pool: _Pool) -> np.ndarray:
    """The best window of ``m`` consecutive images of the cycle ``x`` (4 or 8 images):
    ``high`` over the cycle's windows of ``low`` over each window (``low=cv2.min``,
    ``high=cv2.max``: the largest window minimum), as a min / max network. The result is
    a plane of ``pool``; ``x`` is left alone."""
    k = len(x)
    if m == k:  # one window: all of them
        return _lowest(x, low, pool)
    if m == k - 1:  # every window but one element: the second lowest
        return _second(x, low, high, pool)
    if k == 4:  # m == 2: adjacent pairs
        a, b = high(x[0], x[2], dst=pool.take()), high(x[1], x[3], dst=pool.take())
        low(a, b, dst=a)
        pool.give(b)
        return a
    pairs = [low(x[j], x[(j + 1) % 8], dst=pool.take()) for j in range(8)]
    if m % 2 == 0:  # windows of m / 2 pairs two apart: two 4-cycles of pairs
        a = best_window(pairs[0::2], m // 2, low, high, pool)
        b = best_window(pairs[1::2], m // 2, low, high, pool)
        high(a, b, dst=a)
        pool.give(b, *pairs)
        return a
    # m == 5: each window of 4 (two pairs) with the point after it
    out = pool.take()
    for s in range(8):
        win = low(pairs[s], pairs[(s + 2) % 8], dst=pool.take())
        low(win, x[(s + 4) % 8], dst=win)
        if s == 0:
            out[...] = win
        else:
            high(out, win, dst=out)
        pool.give(win)
    pool.give(*pairs)
    return out


def _second(x: list[np.ndarray], low: MinMax, high: MinMax, pool: _Pool) -> np.ndarray:
    """The second lowest of 2, 4 or 8 images (``low=cv2.min``: the second smallest), from
    the lowest and second lowest of each half: ``low(high(l1, l2), low(s1, s2))``."""
    if len(x) == 2:
        return high(x[0], x[1], dst=pool.take())
    half = len(x) // 2
    l1, l2 = _lowest(x[:half], low, pool), _lowest(x[half:], low, pool)
    s1, s2 = _second(x[:half], low, high, pool), _second(x[half:], low, high, pool)
    high(l1, l2, dst=l1)
    low(s1, s2, dst=s1)
    low(l1, s1, dst=l1)
    pool.give(l2, s1, s2)
    return l1


def _lowest(x: list[np.ndarray], low: MinMax, pool: _Pool) -> np.ndarray:
    out = low(x[0], x[1], dst=pool.take())
    for v in x[2:]:
        low(out, v, dst=out)
    return out


class RingPrefilter:
    """The conservative test of one ring table, on the host.

    Args:
        lut: the ring table (its mask is applied to the candidates).
        bounds: :func:`ring_floor_bounds` of the table.

    Example:
        >>> import numpy as np
        >>> from spherefast_warp import EquidistantModel, build_lut
        >>> cam = EquidistantModel.from_fov(190.0, size_hw=(60, 80))
        >>> lut = build_lut(cam, ring="planar", rc=3.0, cache=False)
        >>> pre = RingPrefilter(lut, ring_floor_bounds(lut, None, "uniform"))
        >>> img = np.zeros((60, 80), np.uint8); img[20:40, 30:50] = 200
        >>> out = np.zeros((60, 80), np.uint16)
        >>> pre.candidates(img, out, 0, 60, pre.scratch(0, 60), threshold=40, n=9)
        >>> bool(out[20, 30]), bool(out[5, 5])
        (True, False)
    """

    def __init__(self, lut: RingLUT, bounds: np.ndarray) -> None:
        self.size_hw = lut.size_hw
        self.points = EVEN if lut.layout == "uniform" else COMPASS
        self.boxes = [
            _Box(
                int(bounds[k, 0]),
                int(bounds[k, 2]),
                int(bounds[k, 1] - bounds[k, 0]) + 2,
                int(bounds[k, 3] - bounds[k, 2]) + 2,
            )
            for k in self.points
        ]
        self.kernels = {(b.kh, b.kw): np.ones((b.kh, b.kw), np.uint8) for b in self.boxes}
        # rows / columns of pixels whose every box starts inside the image
        self.top = max(0, -min(b.dy for b in self.boxes))
        self.bottom = max(0, max(b.dy for b in self.boxes))
        self.left = max(0, -min(b.dx for b in self.boxes))
        self.right = max(0, max(b.dx for b in self.boxes))
        # source rows a band's max / min images read beyond its own rows
        self.up = self.top
        self.down = max(b.dy + b.kh for b in self.boxes)
        mask255 = np.where(lut.mask != 0, 255, 0).astype(np.uint8)
        self.mask255 = np.repeat(mask255[:, :, None], 2, axis=2)
        self.strip = max(8, STRIP_PIXELS // lut.size_hw[1])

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
    ) -> None:
        """Write ``out``: non-zero where a pixel of rows ``row0 .. row1 - 1`` is tested and
        may be a corner, 0 where it cannot be one (a per-frame mask is the caller's).

        Args:
            img: ``[H, W]`` uint8 frame.
            out: ``[row1 - row0, W]`` uint16 (may be a view), row i for image row row0 + i:
                per pixel the (bright, dark) bytes of the test.
            row0, row1: the rows to test.
            scratch: :meth:`scratch` of these rows.
            threshold: FAST threshold t (intensity units).
            n: arc length (9..16).
        """
        for r0 in range(row0, row1, self.strip):
            r1 = min(r0 + self.strip, row1)
            self._strip(img, out[r0 - row0 : r1 - row0], r0, r1, scratch, threshold, n)
        pairs = out.view(np.uint8).reshape(row1 - row0, -1, 2)[:, : self.size_hw[1]]
        cv2.bitwise_and(pairs, self.mask255[row0:row1], dst=pairs)

    def _strip(
        self,
        img: np.ndarray,
        out: np.ndarray,
        row0: int,
        row1: int,
        scratch: Scratch,
        threshold: int,
        n: int,
    ) -> None:
        h, w = self.size_hw
        band = out[:, :w]  # row i is image row row0 + i (past w: row padding, left alone)
        ya, yb = max(row0, self.top), min(row1, h - self.bottom)
        xa, xb = self.left, w - self.right
        if not (ya < yb and xa < xb):
            band.fill(0xFFFF)
            return
        band[: ya - row0].fill(0xFFFF)  # a box reaches out of the image: let them through
        band[yb - row0 :].fill(0xFFFF)
        band[:, :xa].fill(0xFFFF)
        band[:, xb:].fill(0xFFFF)
        a, b = ya - self.up, min(h, yb + self.down)
        pair, inverse = scratch.pair[: b - a], scratch.inverse[: b - a]
        cv2.merge([img[a:b], cv2.bitwise_not(img[a:b], dst=inverse)], dst=pair)
        for key, image in scratch.images.items():
            cv2.dilate(pair, self.kernels[key], dst=image[: b - a], anchor=(0, 0))
        inner = band[ya - row0 : yb - row0, xa:xb].view(np.uint8).reshape(yb - ya, -1, 2)
        self._test(inner, scratch, a, ya, yb, xa, xb, threshold, n)

    def _test(
        self,
        out: np.ndarray,
        scratch: Scratch,
        a: int,
        ya: int,
        yb: int,
        xa: int,
        xb: int,
        threshold: int,
        n: int,
    ) -> None:
        def view(b: _Box) -> np.ndarray:
            image = scratch.images[(b.kh, b.kw)]  # its row 0 is image row a
            return image[ya + b.dy - a : yb + b.dy - a, xa + b.dx : xb + b.dx]

        pool = _Pool(scratch, (yb - ya, xb - xa))
        m = n * len(self.points) // 16  # the points every arc of n covers contiguously
        # channel 0: the best window's least max > c + t; channel 1 the same for 255 - min
        best = best_window([view(b) for b in self.boxes], m, cv2.min, cv2.max, pool)
        centre = scratch.pair[ya - a : yb - a, xa:xb]
        bound = cv2.add(centre, (threshold, threshold, 0, 0), dst=pool.take())
        cv2.compare(best, bound, cv2.CMP_GT, dst=out)
