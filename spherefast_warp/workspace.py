"""The buffers of one detection: everything a frame touches, allocated once.

A :class:`Workspace` belongs to one thread of one detector (so concurrent ``detect``
calls never share state); a :class:`RingStage` is one ring table on the device with its
kernels; :class:`CpuCandidates` holds the CPU sparse path's per-band buffers.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from .config import RingSpec
from .kernels import ROW, SCORE_BINS, FrameParams, RingTable
from .kernels.spread import SCALARS, SpreadParams
from .prefilter import RingPrefilter, Scratch
from .ring import RingLUT


@dataclass(frozen=True)
class RingStage:
    """One ring table on the device, with its kernels (two for ``ring="auto"``)."""

    spec: RingSpec
    lut: RingLUT
    ring: RingTable
    mask: wp.array
    score: wp.Kernel
    nms: wp.Kernel


class Workspace:
    """Per-thread device buffers, so concurrent ``detect`` calls never share state.

    Everything a detection touches is allocated here once: candidates for every pixel
    (so nothing can overflow, whatever the per-call options), the merge grid, the score
    bins, the output rows and the frame params. On CUDA also pinned staging buffers, a
    stream and one captured graph per ring stage and spread (see ``SphereFast._graph``).
    """

    def __init__(
        self,
        size_hw: tuple[int, int],
        device: str,
        bands: list[tuple[int, int]],
        grid: tuple[int, int],
        max_keypoints: int,
    ) -> None:
        h, w = size_hw
        dev = device
        self.size_hw, self.device = (int(h), int(w)), device
        cap = h * w
        self.cuda = dev != "cpu"
        self.scores = wp.zeros((h, w), dtype=wp.int32, device=dev)
        self.arcs = wp.zeros((h, w), dtype=wp.int32, device=dev)
        self.cand_pix = wp.empty(cap, dtype=wp.vec3i, device=dev)
        self.cand_xy = wp.empty(cap, dtype=wp.vec2, device=dev)
        self.merged_xy = wp.empty(cap, dtype=wp.vec2, device=dev)
        self.cand_cell = wp.empty(cap, dtype=wp.int32, device=dev)
        self.cand_round = wp.empty(cap, dtype=wp.vec2i, device=dev)
        self.keep = wp.empty(cap, dtype=wp.int32, device=dev)
        self.cell_items = wp.empty(cap, dtype=wp.int32, device=dev)
        self.cell_pix = wp.empty(cap, dtype=wp.vec3i, device=dev)
        self.cell_xy = wp.empty(cap, dtype=wp.vec2, device=dev)
        self.cell_round = wp.empty(cap, dtype=wp.vec2i, device=dev)
        self.bin_items = wp.empty(cap, dtype=wp.int32, device=dev)
        nb, cells = len(bands), grid[0] * grid[1]
        base = [w * r0 for r0, _ in bands]
        self.base: wp.array = wp.array(base, dtype=wp.int32, device=dev)
        # every counter in one array, zeroed by one memset per frame; the rest are views
        self.counters = wp.zeros(nb + 1 + 2 * cells + 2 * SCORE_BINS, dtype=wp.int32, device=dev)
        edges = np.cumsum([0, nb, 1, cells, cells, SCORE_BINS, SCORE_BINS]).tolist()
        views = [self.counters[a:b] for a, b in zip(edges[:-1], edges[1:])]
        self.count, self.total, self.cells, self.cell_cursor, self.bins, self.bin_cursor = views
        self.cell_start = wp.zeros(cells, dtype=wp.int32, device=dev)
        self.bin_start = wp.zeros(SCORE_BINS, dtype=wp.int32, device=dev)
        self.params = wp.zeros(1, dtype=FrameParams, device=dev)
        self.no_mask = wp.zeros((1, 1), dtype=wp.uint8, device=dev)
        self.graphs: dict[tuple[int, bool], Any] = {}  # (ring stage, spreads) -> graph
        self.post: list[Any] | None = None  # recorded CPU post-processing launches
        self.post_spread: list[Any] | None = None  # the same with the spread kernels
        self.rows_cap = 0
        # spread="grid" / "sphere" (kernels/spread.py): per candidate, then per cell
        self.cell_of = wp.empty(cap, dtype=wp.int32, device=dev)
        self.level = wp.empty(cap, dtype=wp.int32, device=dev)
        self.sel = wp.empty(cap, dtype=wp.int32, device=dev)
        self.spread_items = wp.empty(cap, dtype=wp.int32, device=dev)
        self.last_start = wp.zeros(SCORE_BINS, dtype=wp.int32, device=dev)
        self.sel_start = wp.zeros(SCORE_BINS, dtype=wp.int32, device=dev)
        self.spread = wp.zeros(1, dtype=SpreadParams, device=dev)
        self.spread_cap = 0
        if self.cuda:
            pin = {"device": "cpu", "pinned": True}
            self.stream = wp.Stream(dev)
            self.image = wp.zeros((h, w), dtype=wp.uint8, device=dev)
            self.frame_mask = wp.zeros((h, w), dtype=wp.uint8, device=dev)
            self.host_image: Any = wp.zeros((h, w), dtype=wp.uint8, **pin)
            self.host_params: Any = wp.zeros(1, dtype=FrameParams, **pin)
            self.host_total: Any = wp.zeros(1, dtype=wp.int32, **pin)
            self.host_spread: Any = wp.zeros(1, dtype=SpreadParams, **pin)
        self.ensure_rows(max_keypoints)
        self.ensure_spread(SPREAD_CELLS_MIN)

    def ensure_rows(self, max_keypoints: int) -> None:
        """Output rows for ``max_keypoints`` (at most one per pixel); growing them drops
        the captured graphs, which hold the old buffers."""
        h, w = self.size_hw
        need = min(h * w, max(int(max_keypoints), 4096))
        if need <= self.rows_cap:
            return
        self.rows_cap = need
        self.rows = wp.zeros((need, ROW), dtype=wp.float32, device=self.device)
        if self.cuda:
            self.host_rows: Any = wp.zeros((need, ROW), dtype=wp.float32, device="cpu", pinned=True)
        self.graphs.clear()
        self.post = self.post_spread = None

    def ensure_spread(self, ncells: int) -> None:
        """Spread buffers for ``ncells`` cells (counters zeroed by one memset per frame);
        growing them drops the captured graphs, as :meth:`ensure_rows` does."""
        if ncells <= self.spread_cap:
            return
        need = max(int(ncells), 2 * self.spread_cap)
        self.spread_cap = need
        dev = self.device
        sizes = [SCALARS, SCORE_BINS, SCORE_BINS, need, need]
        self.spread_counters = wp.zeros(sum(sizes), dtype=wp.int32, device=dev)
        edges = np.cumsum([0, *sizes]).tolist()
        views = [self.spread_counters[a:b] for a, b in zip(edges[:-1], edges[1:])]
        self.spread_scalars, self.last_bins, self.sel_bins = views[:3]
        self.spread_cells, self.spread_cursor = views[3:]
        self.spread_cell_start = wp.zeros(need, dtype=wp.int32, device=dev)
        self.graphs.clear()
        self.post = self.post_spread = None


#: Spread cells a workspace holds from the start (grown on demand by ensure_spread).
SPREAD_CELLS_MIN = 4096


class CpuCandidates:
    """CPU buffers of the sparse path, one set per workspace (see
    :meth:`~spherefast_warp.detector.SphereFast._launch_candidates`).

    The score image is all zero between frames: a frame writes corners only and clears
    them again from the corner lists. The radial layout's pre-filter also has candidates
    per band (16 bits a pixel, its rows and halo; allocated on first use), rows padded to
    whole 8-byte words (the candidate kernel reads them as ``uint64``).
    """

    def __init__(self, size_hw: tuple[int, int], bands: list[tuple[int, int]]) -> None:
        h, w = size_hw
        self.scores = wp.zeros((h, w), dtype=wp.int32, device="cpu")
        self.flat_scores = self.scores.flatten()
        self._size_hw, self._bands = (h, w), bands
        self.corners = [wp.empty((r1 - r0) * w, dtype=wp.vec2i, device="cpu") for r0, r1 in bands]
        self.found = wp.zeros(len(bands), dtype=wp.int32, device="cpu")
        self._scratch: dict[tuple[int, int], Scratch] = {}

    @functools.cached_property
    def cand(self) -> list[np.ndarray]:
        """The pre-filter's candidates per band (its halo rows too: a neighbour band
        rewrites those rows meanwhile); only the radial layout's path uses them."""
        h, w = self._size_hw
        rows = [(max(r0 - 1, 0), min(r1 + 1, h)) for r0, r1 in self._bands]
        return [np.zeros((s1 - s0, -(-w // 4) * 4), dtype=np.uint16) for s0, s1 in rows]

    @functools.cached_property
    def words(self) -> list[wp.array]:
        """:attr:`cand` as the ``uint64`` words the candidate kernel reads."""
        return [
            wp.array(c.view(np.uint64), dtype=wp.uint64, device="cpu", copy=False)
            for c in self.cand
        ]

    def scratch(self, stage: int, band: int, pre: RingPrefilter, row0: int, row1: int) -> Scratch:
        """The pre-filter's buffers of one ring stage and band."""
        hit = self._scratch.get((stage, band))
        if hit is None:
            hit = self._scratch[(stage, band)] = pre.scratch(row0, row1)
        return hit
