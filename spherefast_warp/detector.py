"""The detector API: FAST on the sphere for calibrated wide-angle cameras.

References:
    E. Rosten and T. Drummond, "Machine learning for high-speed corner detection",
    ECCV 2006 (FAST); D. Scaramuzza's OCamCalib model; the 2010 ETH ASL report
    "Corner extraction in Omnidirectional Images" (FAST on a sphere).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import warp as wp

from .camera.base import CameraModel
from .config import OPTIONS, DetectorConfig
from .device import ensure_loaded, resolve_device
from .errors import ParameterError
from .images import to_gray_u8
from .kernels import nms_kernel, score_kernel
from .keypoints import Keypoints
from .lut import RingLUT, build_lut
from .suppression import merge_positions

#: The default ring (see :data:`spherefast_warp.config.AUTO_RINGS`).
DEFAULT_RING = OPTIONS["ring"].default


class _Workspace:
    """Per-thread device buffers, so concurrent ``detect`` calls never share state.

    Everything a detection touches is allocated here once; on CUDA that includes pinned
    host staging buffers, a stream and one captured CUDA graph per (threshold, n).
    """

    def __init__(self, device: str, size_hw: tuple[int, int], bands: list[tuple[int, int]],
                 nonmax: bool, prefetch: int) -> None:  # fmt: skip
        h, w = size_hw
        self.scores = wp.zeros((h, w), dtype=wp.int32, device=device)
        self.arcs = wp.zeros((h, w), dtype=wp.int32, device=device)
        rows = max(r1 - r0 for r0, r1 in bands)
        # With strict 3x3 NMS no two survivors touch, so a band of R rows holds at most
        # ceil(R/2) * ceil(W/2) of them: the buffers can never overflow.
        self.cap = ((rows + 1) // 2) * ((w + 1) // 2) if nonmax else rows * w
        self.count = wp.zeros(len(bands), dtype=wp.int32, device=device)
        self.out_int = [wp.zeros((self.cap, 3), dtype=wp.int32, device=device) for _ in bands]
        self.out_xy = [wp.zeros((self.cap, 2), dtype=wp.float32, device=device) for _ in bands]
        self.cuda = device != "cpu"
        if self.cuda:
            self.image = wp.zeros((h, w), dtype=wp.uint8, device=device)
            self.stream = wp.Stream(device)
            self.prefetch = min(prefetch, self.cap)
            pin = {"device": "cpu", "pinned": True}
            self.host_image = wp.zeros((h, w), dtype=wp.uint8, **pin)
            self.host_count = wp.zeros(1, dtype=wp.int32, **pin)
            self.host_int = wp.zeros((self.cap, 3), dtype=wp.int32, **pin)
            self.host_xy = wp.zeros((self.cap, 2), dtype=wp.float32, **pin)
            self.graphs: dict[tuple[int, int], Any] = {}


class SphereFast:
    """FAST corners with a sampling ring that follows the lens.

    Args:
        model: the camera model (any :class:`~spherefast_warp.camera.CameraModel`).
        threshold: FAST intensity threshold t, 1..254.
        n: contiguous arc length, 9..16 (fast9 .. fast16).
        ring: ring geometry: "auto" (the default: "shape" for n < 12, "circle" with
            rc = 3.75 for n >= 12, as measured best), "planar" (OpenCV's circle),
            "circle" (bilinear radius-rc circle), "constant", "linear", "lens" (the 2010
            report's sphere rings), "shape" (sphere ring of fixed mean image radius).
        rc: ring radius at the optical axis, pixels (None: 3, or the "auto" choice).
        k: growth coefficient of "linear" / "lens" (None: the mode's default).
        apex_shift: move each corner towards the middle of its passing arc by this
            fraction of the ring offset (None: 0 for "planar", else 0.7).
        merge: after the apex shift, drop a corner when a better one lies within
            ``merge * rc`` pixels, and move each survivor to the mean position of itself
            and the duplicates it dropped (None: 0 for "planar", else 1.3); 0 disables it.
        nonmax: 3x3 non-maximum suppression on the score.
        max_keypoints: keep at most this many (the best by score).
        mask: optional ``[H, W]`` mask, non-zero where detection is allowed.
        device: Warp device ("cpu", "cuda:0", ...); None picks CUDA when present.
        threads: CPU row bands run in parallel on this many threads (None: all cores).

    Raises:
        ParameterError: an option out of range.
        DeviceError: the device does not exist.

    Example:
        >>> import numpy as np
        >>> from spherefast_warp import EquidistantModel, SphereFast
        >>> cam = EquidistantModel.from_fov(190.0, size_hw=(120, 160))
        >>> img = np.zeros((120, 160), np.uint8); img[40:80, 60:100] = 200
        >>> kps = SphereFast(cam, threshold=40, ring="planar", device="cpu").detect(img)
        >>> len(kps) > 0
        True
    """

    def __init__(
        self,
        model: CameraModel,
        config: DetectorConfig | None = None,
        *,
        mask: np.ndarray | None = None,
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
            config = config.replace(ring=lut.ring, rc=lut.rc)
        self.config = config
        res = config.resolved()
        self.threshold = res.threshold
        self.n = res.n
        self.max_keypoints = res.max_keypoints
        ring, rc, k, apex_shift, merge = res.ring, res.rc, config.k, res.apex_shift, res.merge
        self.merge = float(merge)
        self.model = model
        self.apex_shift = float(apex_shift)
        self.nonmax = bool(res.nonmax)
        self.device = resolve_device(device)
        if lut is None:
            lut = build_lut(model, ring=ring, rc=rc, k=k, mask=mask)
        elif lut.size_hw != model.size_hw:
            raise ParameterError(f"the LUT was built for {lut.size_hw}, model is {model.size_hw}")
        self.lut = lut
        self.merge_radius_px = self.merge * lut.rc
        h, w = model.size_hw
        if threads is None:
            threads = os.cpu_count() or 1
        nb = 1 if self.device != "cpu" else max(1, min(int(threads), h // 16 or 1))
        edges = np.linspace(0, h, nb + 1).round().astype(int)
        self._bands = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]
        self._pool = ThreadPoolExecutor(len(self._bands)) if len(self._bands) > 1 else None
        dev = self.device
        self._lut_dev = wp.array(lut.packed, dtype=wp.int32, device=dev)
        self._mask_dev = wp.array(lut.mask, dtype=wp.uint8, device=dev)
        radial = lut.radial if lut.layout == "radial" else None
        table = radial.kernel_table() if radial is not None else np.zeros((2, 6), np.float32)
        frame = radial.frame() if radial is not None else np.zeros(12, np.float32)
        self._table_dev = wp.array(table, dtype=wp.float32, device=dev)
        self._frame_dev = wp.array(frame, dtype=wp.float32, device=dev)
        self._local = threading.local()

    # ------------------------------------------------------------------------------

    @property
    def ring(self) -> str:
        return self.lut.ring

    @property
    def settings(self) -> dict[str, Any]:
        """The detector's settings as a JSON-serialisable dict."""
        return {
            "ring": self.lut.ring,
            "threshold": self.threshold,
            "n": self.n,
            "rc": self.lut.rc,
            "k": self.lut.k,
            "apex_shift": self.apex_shift,
            "merge": self.merge,
            "nonmax": self.nonmax,
            "max_keypoints": self.max_keypoints,
            "device": self.device,
            "lut_bytes_per_pixel": self.lut.bytes_per_pixel,
        }

    def _workspace(self) -> _Workspace:
        ws = getattr(self._local, "ws", None)
        if ws is None:
            ws = _Workspace(self.device, self.model.size_hw, self._bands, self.nonmax,
                            prefetch=max(4096, min(self.max_keypoints, 65536)))  # fmt: skip
            self._local.ws = ws
        return ws

    def _kernels(self, n: int) -> tuple[wp.Kernel, wp.Kernel]:
        score, nms = score_kernel(n, self.lut.layout), nms_kernel(self.lut.layout)
        ensure_loaded(score, self.device)
        ensure_loaded(nms, self.device)
        return score, nms

    def _launch_band(self, ws: _Workspace, img: wp.array, t: int, n: int, b: int,
                     stream: Any = None) -> None:  # fmt: skip
        """Score and suppress band ``b`` (its rows plus a 1-row halo of scores).

        The halo rows are scored by both neighbouring bands, with identical values, so a
        band's NMS never waits for another band: one launch pair per band and call.
        """
        score, nms = self._kernels(n)
        h, w = self.model.size_hw
        r0, r1 = self._bands[b]
        s0, s1 = max(r0 - 1, 0), min(r1 + 1, h)
        span, cols = (w, 1) if self.device == "cpu" else (1, w)
        dev = self.device
        common = [self._lut_dev, self._table_dev, self._frame_dev]
        wp.launch(
            score,
            dim=(s1 - s0, cols),
            device=dev,
            stream=stream,
            inputs=[img, self._mask_dev, *common, t, s0, span, ws.scores, ws.arcs],
        )
        wp.launch(nms, dim=(r1 - r0, cols), device=dev, stream=stream,
                  inputs=[ws.scores, ws.arcs, *common, int(self.nonmax), self.apex_shift,
                          r0, span, ws.count[b : b + 1], ws.out_int[b], ws.out_xy[b]])  # fmt: skip

    def _graph(self, ws: _Workspace, t: int, n: int) -> Any:
        """The captured CUDA graph of one detection: upload, zero, score, NMS, download."""
        graph = ws.graphs.get((t, n))
        if graph is None:
            self._kernels(n)
            with wp.ScopedDevice(self.device), wp.ScopedStream(ws.stream):
                with wp.ScopedCapture(device=self.device, stream=ws.stream) as cap:
                    st = ws.stream
                    wp.copy(ws.image, ws.host_image, stream=st)
                    ws.count.zero_()
                    self._launch_band(ws, ws.image, t, n, 0, stream=st)
                    wp.copy(ws.host_count, ws.count, stream=st)
                    wp.copy(ws.host_int, ws.out_int[0], count=ws.prefetch * 3, stream=st)
                    wp.copy(ws.host_xy, ws.out_xy[0], count=ws.prefetch * 2, stream=st)
            graph = ws.graphs[(t, n)] = cap.graph
        return graph

    def detect(self, image: Any, mask: Any = None, **overrides: Any) -> Keypoints:
        """Detect corners in one image.

        Args:
            image: ``[H, W]`` uint8 gray (or BGR/BGRA, or 0..255 numbers), the
                calibration's size.
            threshold: per-call override of the FAST threshold.
            n: per-call override of the arc length.

        Returns:
            :class:`~spherefast_warp.keypoints.Keypoints`, best score first.

        Raises:
            ImageShapeError: wrong size, channels or dtype.
            ParameterError: threshold or n out of range.
        """
        cfg = self.config.with_frame(**overrides).resolved()
        t, arc_n = cfg.threshold, cfg.n
        gray = to_gray_u8(image, self.model.size_hw)
        ws = self._workspace()
        if ws.cuda:
            self._submit_cuda(ws, gray, t, arc_n)
            return self._finish_cuda(ws)
        self._run_cpu(ws, gray, t, arc_n)
        counts = np.minimum(ws.count.numpy(), ws.cap)
        ints = [ws.out_int[b].numpy()[: counts[b]] for b in range(len(self._bands))]
        xys = [ws.out_xy[b].numpy()[: counts[b]] for b in range(len(self._bands))]
        return self._collect(np.concatenate(ints), np.concatenate(xys))

    def _run_cpu(self, ws: _Workspace, gray: np.ndarray, t: int, n: int) -> None:
        """The kernels of one CPU detection: row bands in parallel on the thread pool."""
        img = wp.array(gray, dtype=wp.uint8, device="cpu", copy=False)
        ws.count.zero_()
        self._kernels(n)
        if self._pool is None:
            for b in range(len(self._bands)):
                self._launch_band(ws, img, t, n, b)
        else:
            list(self._pool.map(lambda b: self._launch_band(ws, img, t, n, b),
                                range(len(self._bands))))  # fmt: skip

    def detect_batch(self, frames: Any, **overrides: Any) -> list[Keypoints]:
        """Detect corners in many frames (offline throughput); results in frame order.

        On CUDA, frames go round-robin through several workspaces on their own streams,
        so one frame's upload overlaps another's kernels and download. On the CPU the
        row bands already use every core, so frames run one after another.

        Args:
            frames: an iterable of images (each as for :meth:`detect`) or an
                ``[F, H, W]`` array.

        Raises:
            ImageShapeError, ParameterError: as :meth:`detect`.
        """
        cfg = self.config.with_frame(**overrides).resolved()
        t, arc_n = cfg.threshold, cfg.n
        if self.device == "cpu":
            return [self.detect(f, **overrides) for f in frames]
        pool = getattr(self._local, "batch_ws", None)
        if pool is None:
            pool = self._local.batch_ws = [self._workspace()] + [
                _Workspace(self.device, self.model.size_hw, self._bands, self.nonmax,
                           prefetch=max(4096, min(self.max_keypoints, 65536)))
                for _ in range(2)
            ]  # fmt: skip
        out: list[Keypoints] = []
        pending: list[_Workspace | None] = [None] * len(pool)
        i = 0
        for i, frame in enumerate(frames):
            slot = i % len(pool)
            if pending[slot] is not None:
                out.append(self._finish_cuda(pool[slot]))
            gray = to_gray_u8(frame, self.model.size_hw)
            self._submit_cuda(pool[slot], gray, t, arc_n)
            pending[slot] = pool[slot]
        count = len(out) + sum(p is not None for p in pending)
        for j in range(len(out), count):
            slot = j % len(pool)
            out.append(self._finish_cuda(pool[slot]))
            pending[slot] = None
        return out

    def _submit_cuda(self, ws: _Workspace, gray: np.ndarray, t: int, n: int) -> None:
        graph = self._graph(ws, t, n)
        wp.synchronize_stream(ws.stream)  # the staging buffer may still be uploading
        np.copyto(ws.host_image.numpy(), gray)
        wp.capture_launch(graph, stream=ws.stream)

    def _finish_cuda(self, ws: _Workspace) -> Keypoints:
        wp.synchronize_stream(ws.stream)
        count = min(int(ws.host_count.numpy()[0]), ws.cap)
        if count > ws.prefetch:
            wp.copy(ws.host_int, ws.out_int[0], count=count * 3, stream=ws.stream)
            wp.copy(ws.host_xy, ws.out_xy[0], count=count * 2, stream=ws.stream)
            wp.synchronize_stream(ws.stream)
        # copies: the pinned buffers are reused by the next frame
        return self._collect(ws.host_int.numpy()[:count].copy(), ws.host_xy.numpy()[:count].copy())

    def _collect(self, ints_all: np.ndarray, xy_all: np.ndarray) -> Keypoints:
        size_hw = self.model.size_hw
        if len(ints_all) == 0:
            return Keypoints.empty(tuple(size_hw))
        order = np.lexsort((ints_all[:, 0], ints_all[:, 1], -ints_all[:, 2]))
        xy = xy_all[order]
        if self.merge_radius_px > 0:
            keep, xy = merge_positions(xy, self.merge_radius_px, size_hw)
            order, xy = order[keep], xy[keep]
        total = len(order)
        order = order[: self.max_keypoints]
        ints_all = ints_all[order]
        xy = xy[: self.max_keypoints].astype(np.float32)
        h, w = size_hw
        np.clip(xy[:, 0], 0, w - 1, out=xy[:, 0])
        np.clip(xy[:, 1], 0, h - 1, out=xy[:, 1])
        bearings, _ = self.model.unproject(xy.astype(np.float64))
        return Keypoints(
            xy=xy,
            bearings=bearings.astype(np.float32),
            scores=(ints_all[:, 2] / 256.0 - 1.0).astype(np.float32),
            pixels=ints_all[:, :2].astype(np.int32),
            truncated=total > self.max_keypoints,
            total=total,
            image_size_hw=(int(h), int(w)),
        )

    def close(self) -> None:
        """Release the worker threads (device buffers go with the object)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __repr__(self) -> str:
        s = self.settings
        return (f"SphereFast(ring={s['ring']!r}, threshold={s['threshold']}, n={s['n']}, "
                f"device={s['device']!r}, {self.model!r})")  # fmt: skip
