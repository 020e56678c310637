"""The detector API: FAST on the sphere for calibrated wide-angle cameras.

One detection runs entirely on the detector's Warp device, CPU or CUDA, from one kernel
source: the segment test and score (:mod:`~spherefast_warp.kernels.fast`), 3x3 NMS with
the apex shift (:mod:`~spherefast_warp.kernels.nms`) and the edge-response test
(:mod:`~spherefast_warp.kernels.edge`), the merge of duplicates
(:mod:`~spherefast_warp.kernels.merge`), the deterministic order, truncation, clipping
and bearings (:mod:`~spherefast_warp.kernels.order`). The host receives only the final
keypoints. On CUDA a detection is one captured graph (upload, kernels, the count's
download) per ring and thread, replayed for every frame; per-frame options are device
scalars read at replay, so no option change recaptures a graph or compiles a kernel.

References:
    E. Rosten and T. Drummond, "Machine learning for high-speed corner detection",
    ECCV 2006 (FAST); D. Scaramuzza's OCamCalib model; the 2010 ETH ASL report
    "Corner extraction in Omnidirectional Images" (FAST on a sphere).
"""

from __future__ import annotations

import functools
import logging
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

import numpy as np
import warp as wp

from .camera.base import CameraModel
from .config import OPTIONS, DetectorConfig, RingSpec
from .device import ensure_loaded, resolve_device
from .errors import ParameterError
from .images import to_gray_u8
from .kernels import (
    ROW,
    RingTable,
    bearing_func,
    bin_fill,
    cell_count,
    cell_fill,
    device_model,
    merge,
    nms_kernel,
    output_kernel,
    score_kernel,
)
from .kernels.corner_list import clear_scores, corner_nms_kernel
from .kernels.edge import edge_k
from .kernels.fast import candidate_score_kernel
from .kernels.native_rows import NATIVE_LAYOUTS, block_offsets, row_score_kernel
from .kernels.spread import KERNELS as SPREAD_KERNELS
from .kernels.spread import cell_fill as spread_cell_fill
from .kernels.spread import cells_kernel, spread_classes, spread_levels, spread_select
from .keypoints import Keypoints
from .masks import check_mask
from .prefilter import RingPrefilter, ring_floor_bounds
from .region_tracker import ValidRegionTracker
from .ring import RingLUT, build_lut
from .spread import SpreadField, SpreadPlan
from .valid_region import ValidRegion, ring_reach_px
from .workspace import CpuCandidates, RingStage, Workspace

log = logging.getLogger("spherefast")

#: The default ring (see :data:`spherefast_warp.config.AUTO_RINGS`).
DEFAULT_RING = OPTIONS["ring"].default
#: Grid cell of the merge's neighbour search, pixels.
MERGE_CELL_PX = 4


class _CaptureGate:
    """Keeps CUDA graph captures apart from every other use of the device.

    While one thread captures, Warp refuses stream synchronisation anywhere on the device,
    and work queued without an explicit stream would land in the graph being captured. So
    a capture (rare: once per ring and workspace) waits until no detection is between its
    first and last device call, and holds new ones off while it runs.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._users = 0
        self._capturing = False

    @contextmanager
    def use(self) -> Any:
        with self._cond:
            self._cond.wait_for(lambda: not self._capturing)
            self._users += 1
        try:
            yield
        finally:
            with self._cond:
                self._users -= 1
                self._cond.notify_all()

    @contextmanager
    def capture(self) -> Any:
        with self._cond:
            self._cond.wait_for(lambda: not self._capturing and self._users == 0)
            self._capturing = True
        try:
            yield
        finally:
            with self._cond:
                self._capturing = False
                self._cond.notify_all()


_GATES: dict[str, _CaptureGate] = {}
_GATES_LOCK = threading.Lock()


def _gate(device: str) -> _CaptureGate:
    with _GATES_LOCK:
        return _GATES.setdefault(device, _CaptureGate())


#: Marks a workspace whose detection could not be captured as a CUDA graph.
_UNCAPTURED = object()
#: Threads of each post-processing launch on CUDA (each walks the candidates by stride).
CUDA_POST_THREADS = 16384


class SphereFast:
    """FAST corners with a sampling ring that follows the lens.

    Args:
        model: the camera model (any :class:`~spherefast_warp.camera.CameraModel`).
        config: every detector option (:class:`~spherefast_warp.config.DetectorConfig`;
            None: the defaults). Keyword ``overrides`` replace single options
            (``SphereFast(model, threshold=30, ring="planar")``).
        mask: optional ``[H, W]`` mask, non-zero where detection is allowed (built into
            the ring table; a per-call mask is an argument of :meth:`detect`), or
            ``"auto"``: the camera's valid region, from the calibration and fitted to the
            frames as they come (image circle, catadioptric blind spot, shrunk by the
            ring's reach; :class:`~spherefast_warp.region_tracker.ValidRegionTracker`),
            kept current over the stream; :attr:`valid_region` describes it.
        device: Warp device ("cpu", "cuda:0", ...); None picks CUDA when present.
        threads: CPU row bands run in parallel on this many threads (None: all cores).
        lut: a prebuilt ring table (its ring and rc then replace the config's).

    Raises:
        ParameterError: an option out of range, or a mask of the wrong shape.
        DeviceError: the device does not exist.

    Example:
        A bright square, slightly blurred (a sharp one has equal scores along its sides,
        which strict non-maximum suppression removes, in OpenCV's FAST too):

        >>> import cv2, numpy as np
        >>> from spherefast_warp import EquidistantModel, SphereFast
        >>> cam = EquidistantModel.from_fov(190.0, size_hw=(120, 160))
        >>> img = np.zeros((120, 160), np.uint8); img[40:80, 60:100] = 200
        >>> img = cv2.GaussianBlur(img, (0, 0), 1.0)
        >>> kps = SphereFast(cam, threshold=40, ring="planar", device="cpu").detect(img)
        >>> kps.pixels.tolist()  # OpenCV's FastFeatureDetector finds the same four
        [[61, 41], [98, 41], [61, 78], [98, 78]]
    """

    def __init__(
        self,
        model: CameraModel,
        config: DetectorConfig | None = None,
        *,
        mask: np.ndarray | str | None = None,
        device: str | None = None,
        threads: int | None = None,
        lut: RingLUT | None = None,
        **overrides: Any,
    ) -> None:
        if not isinstance(model, CameraModel):
            raise ParameterError(f"model must be a CameraModel, got {type(model).__name__}")
        if config is not None and not isinstance(config, DetectorConfig):
            raise ParameterError(f"config must be a DetectorConfig, got {type(config).__name__}")
        config = (config or DetectorConfig()).replace(**overrides)
        if lut is not None:
            if lut.size_hw != model.size_hw:
                raise ParameterError(
                    f"the LUT was built for {lut.size_hw}, model is {model.size_hw}"
                )
            config = config.replace(ring=lut.ring, rc=lut.rc)
        self.config = config
        self.model = model
        self.device = resolve_device(device)
        h, w = model.size_hw
        if threads is None:
            threads = os.cpu_count() or 1
        nb = 1 if self.device != "cpu" else max(1, min(int(threads), h // 16 or 1))
        edges = np.linspace(0, h, nb + 1).round().astype(int)
        self._bands = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]
        self._pool = ThreadPoolExecutor(len(self._bands)) if len(self._bands) > 1 else None
        self._grid = ((w - 1) // MERGE_CELL_PX + 1, (h - 1) // MERGE_CELL_PX + 1)
        auto = isinstance(mask, str)
        if auto and mask != "auto":
            raise ParameterError(f'mask must be an [H, W] array, None or "auto", got {mask!r}')
        table_mask = None if isinstance(mask, str) else mask
        self._stages: list[RingStage] = []
        for spec in config.ring_specs():
            table = (
                lut
                if lut is not None
                else build_lut(
                    model, ring=spec.ring, rc=spec.rc, k=spec.k, mask=table_mask, layout=spec.layout
                )
            )
            if not table.mask.any():
                raise ParameterError(
                    f"no pixel of the {w}x{h} image can be tested with ring {spec.ring!r}: the "
                    "model's valid field of view and the mask leave none with its whole ring "
                    "inside the image"
                )
            self._stages.append(self._upload(spec, table))
        self._tracker: ValidRegionTracker | None = None
        if auto:
            reach = np.maximum.reduce([ring_reach_px(s.lut) for s in self._stages])
            self._tracker = ValidRegionTracker(model, ring_radius_px=reach)
        self._region_lock = threading.Lock()
        # the region as the kernels read it, converted once per change, not per frame
        self._region_u8: np.ndarray | None = None
        self._bearing = _device_bearing(model, self.device)
        self._output = output_kernel(self._bearing[0])
        self._spread_cells = cells_kernel(self._bearing[0])
        post = (cell_count, cell_fill, merge, bin_fill, self._output, self._spread_cells)
        for kernel in (*post, *SPREAD_KERNELS):
            ensure_loaded(kernel, self.device)
        self._spread_fields: dict[int, SpreadField] = {}
        self._spread_lock = threading.Lock()
        self._local = threading.local()
        self._frame_cache: dict[tuple, tuple[DetectorConfig, int]] = {}
        self._default = self._frame(())

    def _upload(self, spec: RingSpec, lut: RingLUT) -> RingStage:
        dev = self.device
        ring = RingTable()
        ring.lut = wp.array(lut.packed, dtype=wp.int32, device=dev)
        radial = lut.radial if lut.layout == "radial" else None
        table = radial.kernel_table() if radial is not None else np.zeros((2, 6), np.float32)
        frame = radial.frame() if radial is not None else np.zeros(12, np.float32)
        ring.table = wp.array(table, dtype=wp.float32, device=dev)
        ring.frame = wp.array(frame, dtype=wp.float32, device=dev)
        score, nms = score_kernel(lut.layout), nms_kernel(lut.layout)
        ensure_loaded(score, dev)
        ensure_loaded(nms, dev)
        mask: wp.array = wp.array(lut.mask, dtype=wp.uint8, device=dev)
        return RingStage(spec, lut, ring, mask, score, nms)

    # -- the public surface --------------------------------------------------------------

    @property
    def lut(self) -> RingLUT:
        """The ring table of the configured ``n``."""
        return self._stages[self._default[1]].lut

    @property
    def ring(self) -> str:
        return self.lut.ring

    @property
    def threshold(self) -> int:
        return self.config.threshold

    @property
    def n(self) -> int:
        return self.config.n

    @property
    def settings(self) -> dict[str, Any]:
        """The detector's resolved settings as a JSON-serialisable dict."""
        return {
            **self.config.resolved().to_dict(),
            "device": self.device,
            "layout": self.lut.layout,
            "lut_bytes_per_pixel": self.lut.bytes_per_pixel,
        }

    def detect(self, image: Any, mask: Any = None, **overrides: Any) -> Keypoints:
        """Detect corners in one image.

        Args:
            image: ``[H, W]`` uint8 gray (or BGR/BGRA; other dtypes by the rule of
                :func:`~spherefast_warp.images.to_gray_u8`: integers 0..255, floats 0..1
                or 0..255), the calibration's size.
            mask: optional ``[H, W]`` array for this call only, non-zero where detection is
                allowed (on top of the detector's own mask).
            overrides: per-call values of the per-frame options (threshold, n, nonmax,
                apex_shift, merge, max_keypoints, spread, spread_cells; see
                :class:`~spherefast_warp.config.DetectorConfig`). With ``ring="auto"`` a
                per-call ``n`` uses the ring that ``ring="auto"`` gives for that ``n``.

        Returns:
            :class:`~spherefast_warp.keypoints.Keypoints`, best score first.

        Raises:
            ImageShapeError: wrong size, channels or dtype of the image.
            ParameterError: an unknown, build-time or out-of-range option, or a bad mask.
        """
        cfg, stage = self._frame(tuple(sorted(overrides.items())))
        gray = to_gray_u8(image, self.model.size_hw)
        fmask = self._frame_mask(gray, mask)
        ws = self._workspace()
        if ws.cuda:
            self._submit_cuda(ws, gray, fmask, cfg, stage)
            return self._finish_cuda(ws, cfg)
        return self._run_cpu(ws, gray, fmask, cfg, stage)

    def detect_batch(self, frames: Any, **overrides: Any) -> list[Keypoints]:
        """Detect corners in many frames (offline throughput); results in frame order.

        On CUDA, frames go round-robin through several workspaces on their own streams,
        so one frame's upload overlaps another's kernels and download. On the CPU the
        row bands already use every core, so frames run one after another.

        Args:
            frames: an iterable of images (each as for :meth:`detect`) or an
                ``[F, H, W]`` array.
            overrides: per-frame options, as for :meth:`detect`.

        Raises:
            ImageShapeError, ParameterError: as :meth:`detect`.
        """
        cfg, stage = self._frame(tuple(sorted(overrides.items())))
        if self.device == "cpu":
            return [self.detect(f, **overrides) for f in frames]
        pool = getattr(self._local, "batch_ws", None)
        if pool is None:
            pool = self._local.batch_ws = [
                self._workspace(),
                self._new_workspace(),
                self._new_workspace(),
            ]
        out: list[Keypoints] = []
        pending: list[bool] = [False] * len(pool)
        count = 0
        for i, frame in enumerate(frames):
            slot = i % len(pool)
            if pending[slot]:
                out.append(self._finish_cuda(pool[slot], cfg))
            gray = to_gray_u8(frame, self.model.size_hw)
            self._submit_cuda(pool[slot], gray, self._frame_mask(gray, None), cfg, stage)
            pending[slot] = True
            count = i + 1
        for j in range(len(out), count):
            out.append(self._finish_cuda(pool[j % len(pool)], cfg))
        return out

    def close(self) -> None:
        """Release the worker threads (device buffers go with the object)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __repr__(self) -> str:
        s = self.settings
        return (
            f"SphereFast(ring={s['ring']!r}, threshold={s['threshold']}, n={s['n']}, "
            f"device={s['device']!r}, {self.model!r})"
        )

    # -- per-frame options ---------------------------------------------------------------

    def _frame(self, overrides: tuple) -> tuple[DetectorConfig, int]:
        """(resolved per-frame config, stage index) for a call's overrides (memoised:
        validation is done once per distinct set of overrides)."""
        hit = self._frame_cache.get(overrides)
        if hit is not None:
            return hit
        cfg = self.config.with_frame(**dict(overrides))
        spec = cfg.ring_spec()
        index = [s.spec for s in self._stages].index(spec) if len(self._stages) > 1 else 0
        entry = (cfg.resolved(), index)
        if len(self._frame_cache) < 256:
            self._frame_cache[overrides] = entry
        return entry

    def _write_params(self, target: Any, cfg: DetectorConfig, stage: int, fmask: bool) -> None:
        radius = float(cfg.merge) * float(self._stages[stage].lut.rc)  # type: ignore[arg-type]
        r2 = int(math.floor(radius * radius + 1e-9)) if radius > 0 else -1
        reach = (max(r2, 0) and int(math.floor(radius)) + MERGE_CELL_PX - 1) // MERGE_CELL_PX
        p = target.numpy()
        p["threshold"], p["n"], p["nonmax"] = cfg.threshold, cfg.n, int(cfg.nonmax)
        p["max_keypoints"], p["merge_r2"], p["merge_reach"] = cfg.max_keypoints, r2, reach
        p["use_frame_mask"], p["apex_shift"] = int(fmask), cfg.apex_shift
        p["edge_k"] = edge_k(cfg.edge)  # type: ignore[arg-type]

    def spread_plan(self, **overrides: Any) -> SpreadPlan:
        """The cells that ``spread`` uses with these per-frame options (see
        :mod:`spherefast_warp.spread`): what :meth:`detect` with the same overrides uses.

        Raises:
            ParameterError: as :meth:`detect`; ``spread="sphere"`` with a model that has
                no device unprojection (a class :func:`~spherefast_warp.kernels.device_model`
                does not know, subclasses included).
        """
        return self._spread_plan(*self._frame(tuple(sorted(overrides.items()))))

    def _spread_plan(self, cfg: DetectorConfig, stage: int) -> SpreadPlan:
        if cfg.spread == "sphere" and self._bearing[0] is None:
            raise ParameterError(
                f'spread="sphere" needs a camera model with a device unprojection; '
                f"{type(self.model).__name__} has none (use spread='grid' or 'top')"
            )
        if cfg.spread == "top":
            return SpreadPlan("top", 0)
        return self._spread_field(stage).plan(cfg.spread, cfg.spread_cells, cfg.max_keypoints)

    def spread_field(self, **overrides: Any) -> SpreadField:
        """The valid field of view that ``spread`` divides into cells (the ring table's
        mask for these per-frame options; built on first use)."""
        return self._spread_field(self._frame(tuple(sorted(overrides.items())))[1])

    def _spread_field(self, stage: int) -> SpreadField:
        with self._spread_lock:
            field = self._spread_fields.get(stage)
            if field is None:
                field = SpreadField(self.model, self._stages[stage].lut.mask)
                self._spread_fields[stage] = field
        return field

    def _write_spread(self, ws: Workspace, target: Any, plan: SpreadPlan) -> None:
        """The frame's spread params into ``target`` (device or staging), after growing
        the workspace's cell buffers to ``plan.ncells`` (call it where the gate allows)."""
        ws.ensure_spread(plan.ncells)
        p = target.numpy()
        p["mode"], p["nside"], p["ncells"] = plan.mode_index, plan.nside, plan.ncells
        p["grid_px"], p["grid_w"] = plan.grid_px, plan.grid_w

    @property
    def valid_region(self) -> ValidRegion | None:
        """The automatic valid region (``mask="auto"``), as fitted so far; else None."""
        return None if self._tracker is None else self._tracker.region

    def _frame_mask(self, gray: np.ndarray, mask: Any) -> np.ndarray | None:
        """This frame's mask: the call's, and the automatic region's (updated with it)."""
        user = None if mask is None else self._check_mask(mask)
        if self._tracker is None:
            return user
        with self._region_lock:
            if self._tracker.update(gray) or self._region_u8 is None:
                self._region_u8 = self._tracker.region.mask.astype(np.uint8)
            region = self._region_u8
        return region if user is None else user & region

    def _check_mask(self, mask: Any) -> np.ndarray:
        return check_mask(mask, self.model.size_hw).astype(np.uint8)

    # -- launches ------------------------------------------------------------------------

    def _new_workspace(self) -> Workspace:
        if self.device == "cpu":
            return Workspace(
                self.model.size_hw, self.device, self._bands, self._grid, self.config.max_keypoints
            )
        with _gate(self.device).use():  # its allocations and memsets run on the device
            return Workspace(
                self.model.size_hw, self.device, self._bands, self._grid, self.config.max_keypoints
            )

    def _workspace(self) -> Workspace:
        ws = getattr(self._local, "ws", None)
        if ws is None:
            ws = self._local.ws = self._new_workspace()
        return ws

    #: CPU detections run the sparse path: the native row kernels
    #: (:mod:`~spherefast_warp.kernels.native_rows`) or, for the radial layout, the host
    #: pre-filter (:mod:`~spherefast_warp.prefilter`) and the candidate kernel, then NMS
    #: over the corner list; False: the per-pixel kernel, as on CUDA (the same corners;
    #: tests and benchmarks compare the two).
    _cpu_prefilter = True

    def _cpu_stage(
        self, stage: int
    ) -> tuple[RingPrefilter | None, wp.Kernel, wp.Kernel, wp.array | None]:
        """(pre-filter, score kernel, NMS kernel, block table) of the sparse CPU path of ring
        ``stage``, built on first use. The native row kernel (every layout but radial) needs
        no pre-filter but, for per-pixel rings, the table of its blocks' shared integer
        offsets (:func:`~spherefast_warp.kernels.native_rows.block_offsets`; a placeholder
        for uniform rings); the radial layout has a pre-filter and no block table."""
        cache = self.__dict__.setdefault("_cpu_stages", {})
        hit = cache.get(stage)
        if hit is None:
            st = self._stages[stage]
            layout = st.lut.layout
            pre: RingPrefilter | None = None
            blocks: wp.array | None = None
            if layout in NATIVE_LAYOUTS:
                score = row_score_kernel(layout)
                table = (
                    np.full((1, 32), -128, np.int8)
                    if layout == "uniform"
                    else block_offsets(st.lut.packed, st.lut.mask, layout)
                )
                blocks = wp.array(table.reshape(table.shape[0], -1), dtype=wp.int8, device="cpu")
            else:  # the sample bounds need the ring table on the device
                pre = RingPrefilter(st.lut, ring_floor_bounds(st.lut, st.ring, layout))
                score = candidate_score_kernel(layout)
            kernels = (score, corner_nms_kernel(layout))
            for kernel in (*kernels, clear_scores):
                ensure_loaded(kernel, "cpu")
            hit = cache[stage] = (pre, *kernels, blocks)
        return hit

    def _launch_candidates(
        self,
        ws: Workspace,
        sp: CpuCandidates,
        gray: np.ndarray,
        fmask: np.ndarray | None,
        cfg: DetectorConfig,
        stage: int,
        b: int,
    ) -> None:
        """Band ``b`` on the CPU: score its rows (plus the 1-row halo) with the native row
        kernel, or pre-filter them and score the candidates; then suppress the band's
        corners from their list."""
        h, w = self.model.size_hw
        r0, r1 = self._bands[b]
        s0, s1 = max(r0 - 1, 0), min(r1 + 1, h)
        pre, score, nms, blocks = self._cpu_stage(stage)
        st = self._stages[stage]
        found = sp.found[b : b + 1]
        img: wp.array = wp.array(gray, dtype=wp.uint8, device="cpu", copy=False)
        fm = ws.no_mask
        if fmask is not None:
            fm = wp.array(fmask, dtype=wp.uint8, device="cpu", copy=False)
        if pre is None:
            wp.launch(
                score,
                dim=s1 - s0,
                device="cpu",
                inputs=[
                    img,
                    st.mask,
                    fm,
                    st.ring.lut,
                    blocks,
                    ws.params,
                    s0,
                    r0,
                    r1,
                    sp.scores,
                    sp.corners[b],
                    found,
                ],
            )
        else:
            scratch = sp.scratch(stage, b, pre, s0, s1)
            pre.candidates(gray, sp.cand[b], s0, s1, scratch, threshold=cfg.threshold, n=cfg.n)
            wp.launch(
                score,
                dim=s1 - s0,
                device="cpu",
                inputs=[
                    img,
                    fm,
                    sp.words[b],
                    st.ring,
                    ws.params,
                    s0,
                    r0,
                    r1,
                    sp.scores,
                    sp.corners[b],
                    found,
                ],
            )
        wp.launch(
            nms,
            dim=1,
            device="cpu",
            inputs=[
                img,
                sp.scores,
                sp.corners[b],
                found,
                st.ring,
                ws.params,
                b,
                ws.base,
                ws.count,
                ws.cand_pix,
                ws.cand_xy,
            ],
        )

    def _launch_band(
        self,
        ws: Workspace,
        img: wp.array,
        fmask: wp.array,
        stage: RingStage,
        b: int,
        stream: Any = None,
    ) -> None:
        """Score and suppress band ``b`` (its rows plus a 1-row halo of scores).

        The halo rows are scored by both neighbouring bands, with identical values, so a
        band's NMS never waits for another band: one launch pair per band and call.
        """
        h, w = self.model.size_hw
        r0, r1 = self._bands[b]
        s0, s1 = max(r0 - 1, 0), min(r1 + 1, h)
        span, cols = (w, 1) if self.device == "cpu" else (1, w)
        dev = self.device
        wp.launch(
            stage.score,
            dim=(s1 - s0, cols),
            device=dev,
            stream=stream,
            inputs=[img, stage.mask, fmask, stage.ring, ws.params, s0, span, ws.scores, ws.arcs],
        )
        wp.launch(
            stage.nms,
            dim=(r1 - r0, cols),
            device=dev,
            stream=stream,
            inputs=[
                img,
                ws.scores,
                ws.arcs,
                stage.ring,
                ws.params,
                r0,
                span,
                b,
                ws.base,
                ws.count,
                ws.cand_pix,
                ws.cand_xy,
            ],
        )

    def _launch_post(
        self, ws: Workspace, threads: int, stream: Any = None, *, spread: bool = True
    ) -> None:
        """Merge, order, spread, truncate and write the output rows (any number of
        candidates: each of ``threads`` threads walks them by stride).

        On the CPU (one thread walking every candidate) the launches are recorded once
        per workspace and replayed: Warp's per-launch argument packing would otherwise
        be a third of the post-processing time. ``spread=False`` leaves out the spread
        kernels (frames with ``spread="top"``; on CUDA such frames replay a graph without
        them)."""
        if self.device == "cpu" and threads == 1:
            steps = ws.post_spread if spread else ws.post
            if steps is None:
                steps = self._post_steps(ws, 1, None, record=True, spread=spread)
                if spread:
                    ws.post_spread = steps
                else:
                    ws.post = steps
            for step in steps:
                step()
            return
        for step in self._post_steps(ws, threads, stream, record=False, spread=spread):
            step()

    def _post_steps(
        self, ws: Workspace, threads: int, stream: Any, *, record: bool, spread: bool = True
    ) -> list:
        """The post-processing as a list of callables (launches and scans), in order."""
        steps: list[Any] = []

        def launch(kernel: wp.Kernel, **kw: Any) -> None:
            cmd = wp.launch(kernel, **kw, record_cmd=True)
            steps.append(cmd.launch if record else functools.partial(cmd.launch, stream))

        def scan(src: wp.array, dst: wp.array) -> None:
            steps.append(functools.partial(wp.utils.array_scan, src, dst, inclusive=False))

        h, w = self.model.size_hw
        dev = self.device
        size, grid = wp.vec2i(w, h), wp.vec2i(*self._grid)
        common = {"dim": threads, "device": dev}
        cands = [ws.params, ws.base, ws.count]
        launch(
            cell_count,
            **common,
            inputs=[
                *cands,
                ws.cand_xy,
                size,
                MERGE_CELL_PX,
                self._grid[0],
                threads,
                ws.cand_cell,
                ws.cand_round,
                ws.cells,
            ],
        )
        scan(ws.cells, ws.cell_start)
        launch(
            cell_fill,
            **common,
            inputs=[
                *cands,
                ws.cand_pix,
                ws.cand_xy,
                ws.cand_cell,
                ws.cand_round,
                ws.cell_start,
                threads,
                ws.cell_cursor,
                ws.cell_items,
                ws.cell_pix,
                ws.cell_xy,
                ws.cell_round,
            ],
        )
        launch(
            merge,
            **common,
            inputs=[
                *cands,
                ws.cand_pix,
                ws.cand_xy,
                ws.cand_cell,
                ws.cand_round,
                ws.cells,
                ws.cell_start,
                ws.cell_items,
                ws.cell_pix,
                ws.cell_xy,
                ws.cell_round,
                grid,
                threads,
                ws.merged_xy,
                ws.keep,
                ws.bins,
                ws.total,
            ],
        )
        scan(ws.bins, ws.bin_start)
        launch(
            bin_fill,
            **common,
            inputs=[
                ws.base,
                ws.count,
                ws.cand_pix,
                ws.keep,
                ws.bin_start,
                threads,
                ws.bin_cursor,
                ws.bin_items,
            ],
        )
        if spread:
            steps.append(ws.spread_counters.zero_)  # on the current (captured) stream
            self._spread_steps(ws, threads, launch, scan)
        launch(
            self._output,
            **common,
            inputs=[
                *cands,
                ws.cand_pix,
                ws.merged_xy,
                ws.keep,
                ws.bins,
                ws.bin_start,
                ws.bin_items,
                ws.spread,
                ws.total,
                ws.sel,
                ws.sel_start,
                size,
                self._bearing[1],
                threads,
                ws.rows,
            ],
        )
        return steps

    def _spread_steps(self, ws: Workspace, threads: int, launch: Any, scan: Any) -> None:
        """The spread kernels (:mod:`~spherefast_warp.kernels.spread`), between the score
        bins and the output; they return at once unless the frame spreads."""
        h, w = self.model.size_hw
        common = {"dim": threads, "device": self.device}
        live = [ws.params, ws.spread, ws.base, ws.count, ws.keep, ws.total]
        launch(
            self._spread_cells,
            **common,
            inputs=[
                ws.params,
                ws.spread,
                ws.base,
                ws.count,
                ws.keep,
                ws.merged_xy,
                ws.total,
                wp.vec2i(w, h),
                self._bearing[1],
                threads,
                ws.cell_of,
                ws.spread_cells,
                ws.spread_scalars,
            ],
        )
        scan(ws.spread_cells, ws.spread_cell_start)
        launch(
            spread_cell_fill,
            **common,
            inputs=[
                *live,
                ws.cell_of,
                ws.spread_cell_start,
                threads,
                ws.spread_cursor,
                ws.spread_items,
            ],
        )
        launch(
            spread_levels,
            **common,
            inputs=[
                *live,
                ws.cand_pix,
                ws.cell_of,
                ws.spread_cells,
                ws.spread_cell_start,
                ws.spread_items,
                threads,
                ws.level,
                ws.spread_scalars,
            ],
        )
        launch(
            spread_classes,
            **common,
            inputs=[*live, ws.cand_pix, ws.level, ws.spread_scalars, threads, ws.last_bins],
        )
        scan(ws.last_bins, ws.last_start)
        launch(
            spread_select,
            **common,
            inputs=[
                *live,
                ws.cand_pix,
                ws.level,
                ws.spread_scalars,
                ws.bins,
                ws.bin_start,
                ws.bin_items,
                ws.last_start,
                threads,
                ws.sel,
                ws.sel_bins,
            ],
        )
        scan(ws.sel_bins, ws.sel_start)

    def _run_cpu(
        self,
        ws: Workspace,
        gray: np.ndarray,
        fmask: np.ndarray | None,
        cfg: DetectorConfig,
        stage: int,
    ) -> Keypoints:
        """One CPU detection: row bands in parallel on the thread pool (the sparse path:
        native row kernels, or for the radial layout pre-filter and candidate kernel; or
        the per-pixel kernels without ``_cpu_prefilter``), then the post-processing
        kernels over exactly the candidates found."""
        ws.ensure_rows(cfg.max_keypoints)
        self._write_params(ws.params, cfg, stage, fmask is not None)
        plan = self._spread_plan(cfg, stage)
        self._write_spread(ws, ws.spread, plan)
        ws.counters.zero_()
        bands = range(len(self._bands))
        sp: CpuCandidates | None = None
        if self._cpu_prefilter:
            sp = ws.__dict__.get("cpu_candidates") or CpuCandidates(self.model.size_hw, self._bands)
            ws.cpu_candidates = sp  # type: ignore[attr-defined]
            self._cpu_stage(stage)
            sp.found.zero_()
            task = lambda b: self._launch_candidates(ws, sp, gray, fmask, cfg, stage, b)  # noqa: E731
        else:
            img: wp.array = wp.array(gray, dtype=wp.uint8, device="cpu", copy=False)
            fm = (
                ws.no_mask
                if fmask is None
                else wp.array(fmask, dtype=wp.uint8, device="cpu", copy=False)
            )
            st = self._stages[stage]
            task = lambda b: self._launch_band(ws, img, fm, st, b)  # noqa: E731
        if self._pool is None:
            for b in bands:
                task(b)
        else:
            list(self._pool.map(task, bands))
        if sp is not None:
            for b in bands:  # the score image is all zero again for the next frame
                wp.launch(
                    clear_scores,
                    dim=1,
                    device="cpu",
                    inputs=[sp.corners[b], sp.found[b : b + 1], sp.flat_scores],
                )
        found = int(ws.count.numpy().sum())
        if found:
            self._launch_post(ws, 1, spread=plan.mode != "top")
        total = int(ws.total.numpy()[0])
        return self._keypoints(ws.rows.numpy(), total, cfg)

    def _graph(self, ws: Workspace, stage: int, spread: bool) -> Any:
        """The captured CUDA graph of one detection with ring ``stage``: upload of the
        frame and the params, every kernel, and the download of the survivor count.
        Frames that spread (``spread``) and frames that keep the top scores have a graph
        each: the spread kernels cost ~20 us of launches even when they return at once."""
        key = (stage, spread)
        graph = ws.graphs.get(key)
        if graph is None:
            try:
                with _gate(self.device).capture():
                    graph = self._capture(ws, stage, copies=True, spread=spread)
            except Exception as exc:  # noqa: BLE001 - any capture failure: run uncaptured
                # A driver or Warp version that cannot capture part of the sequence (e.g.
                # the scans) still detects correctly, launch by launch, only slower.
                log.warning("CUDA graph capture failed (%s); detecting without graphs", exc)
                ws.stream = wp.Stream(self.device)  # never reuse a stream left mid-capture
                graph = _UNCAPTURED
            ws.graphs[key] = graph
        return graph

    def _capture(self, ws: Workspace, stage: int, *, copies: bool, spread: bool) -> Any:
        """Capture one detection on ``ws.stream`` (``copies=False``: the kernels alone,
        reading the frame and params already on the device; for benchmarks; ``spread``:
        with the spread kernels)."""
        with wp.ScopedDevice(self.device), wp.ScopedStream(ws.stream):
            with wp.ScopedCapture(device=self.device, stream=ws.stream) as cap:
                self._enqueue(ws, stage, copies=copies, spread=spread)
        return cap.graph

    def _enqueue(self, ws: Workspace, stage: int, *, copies: bool, spread: bool) -> None:
        """One detection's copies and launches on ``ws.stream``, in order."""
        st = ws.stream
        if copies:
            wp.copy(ws.image, ws.host_image, stream=st)
            wp.copy(ws.params, ws.host_params, stream=st)
            wp.copy(ws.spread, ws.host_spread, stream=st)
        ws.counters.zero_()
        self._launch_band(ws, ws.image, ws.frame_mask, self._stages[stage], 0, stream=st)
        self._launch_post(ws, CUDA_POST_THREADS, stream=st, spread=spread)
        if copies:
            wp.copy(ws.host_total, ws.total, stream=st)

    def _submit_cuda(
        self,
        ws: Workspace,
        gray: np.ndarray,
        fmask: np.ndarray | None,
        cfg: DetectorConfig,
        stage: int,
    ) -> None:
        plan = self._spread_plan(cfg, stage)
        with _gate(self.device).use():
            ws.ensure_rows(cfg.max_keypoints)
            ws.ensure_spread(plan.ncells)
        spread = plan.mode != "top"
        graph = self._graph(ws, stage, spread)
        with _gate(self.device).use():
            wp.synchronize_stream(ws.stream)  # the staging buffers may still be uploading
            np.copyto(ws.host_image.numpy(), gray)
            self._write_params(ws.host_params, cfg, stage, fmask is not None)
            self._write_spread(ws, ws.host_spread, plan)
            if fmask is not None:
                mask: wp.array = wp.array(fmask, dtype=wp.uint8, device="cpu")
                wp.copy(ws.frame_mask, mask, stream=ws.stream)
            if graph is _UNCAPTURED:
                with wp.ScopedDevice(self.device), wp.ScopedStream(ws.stream):
                    self._enqueue(ws, stage, copies=True, spread=spread)
            else:
                wp.capture_launch(graph, stream=ws.stream)

    def _finish_cuda(self, ws: Workspace, cfg: DetectorConfig) -> Keypoints:
        with _gate(self.device).use():
            wp.synchronize_stream(ws.stream)
            total = int(ws.host_total.numpy()[0])
            kept = min(total, cfg.max_keypoints)
            if kept:
                wp.copy(ws.host_rows, ws.rows, count=kept * ROW, stream=ws.stream)
                wp.synchronize_stream(ws.stream)
        return self._keypoints(ws.host_rows.numpy(), total, cfg)

    def _keypoints(self, rows: np.ndarray, total: int, cfg: DetectorConfig) -> Keypoints:
        """Keypoints from the first output rows (copied: the buffers are reused)."""
        kept = min(total, cfg.max_keypoints)
        r = rows[:kept]
        xy = r[:, 0:2].copy()
        if self._bearing[0] is None:
            bearings = self.model.unproject(xy.astype(np.float64))[0].astype(np.float32)
        else:
            bearings = r[:, 2:5].copy()
        return Keypoints(
            xy=xy,
            bearings=bearings,
            scores=r[:, 5].copy(),
            pixels=r[:, 6:8].astype(np.int32),
            truncated=total > cfg.max_keypoints,
            total=total,
            image_size_hw=(int(self.model.size_hw[0]), int(self.model.size_hw[1])),
        )


def _device_bearing(model: CameraModel, device: str) -> tuple[Any, wp.array]:
    """(the model's device unprojection ``wp.func``, or None, and its params on ``device``).

    A model without a device unprojection (:func:`~spherefast_warp.kernels.device_model`
    returns None for any class it does not know, subclasses included) gets its bearings on
    the host, in float64, after the download.
    """
    dm = device_model(model)
    if dm is None:
        return None, wp.zeros(1, dtype=wp.float64, device=device)
    return bearing_func(dm.kind), wp.array(dm.params, dtype=wp.float64, device=device)
