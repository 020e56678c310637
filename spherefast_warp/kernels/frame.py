"""Per-frame options and the candidate list, as the kernels see them.

Per-frame options (threshold, n, ...) live in a one-element device array of
:class:`FrameParams`, written before each frame: a captured CUDA graph reads them at
replay time, so changing an option never recaptures a graph or compiles a kernel.

Candidates (corners that survived 3x3 NMS) are appended per row band: band ``b`` owns
slots ``base[b] .. base[b] + count[b] - 1`` of the candidate arrays (CPU launches of
different bands run on different threads, and Warp's CPU atomics are not atomic across
threads, so each band has its own counter). The post-processing kernels walk the
candidates ``t = tid, tid + stride, ...`` through :func:`candidate`, so one launch size
serves any count (on CUDA a fixed size inside the graph; on the CPU the exact count).
"""

from __future__ import annotations

import warp as wp


@wp.struct
class FrameParams:
    """Options of one detection (see :class:`spherefast_warp.config.DetectorConfig`).

    ``merge_r2`` is the largest squared pixel distance (between rounded positions) at
    which two detections merge, -1 when merging is off; ``merge_reach`` is how many grid
    cells around a detection's own cell can hold such a neighbour; ``edge_k`` is the
    edge-response test's ratio in its fixed-point form
    (:func:`~spherefast_warp.kernels.edge.edge_k`, 0 = off).
    """

    threshold: wp.int32
    n: wp.int32
    nonmax: wp.int32
    max_keypoints: wp.int32
    merge_r2: wp.int32
    merge_reach: wp.int32
    use_frame_mask: wp.int32
    apex_shift: wp.float32
    edge_k: wp.int32


@wp.func
def candidate(t: int, base: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32)) -> int:
    """Slot of the ``t``-th candidate over all bands, or -1 past the last one."""
    for b in range(count.shape[0]):
        c = count[b]
        if t < c:
            return base[b] + t
        t -= c
    return -1
