"""``spherefast bench``: speed and LUT memory, every figure measured in one run.

For each image (real calibrations from ``../shared/datasets`` when present, and
checkerboard rooms rendered through a 190-degree equidistant lens) and ring it reports
the LUT build time, LUT bytes (per pixel and total), the median detect time after
warm-up (kernels only, and end to end: host image in, keypoints out), the keypoints
found, and OpenCV's planar FAST-9 (the detector users would otherwise pick) on the same
image, with the ratio ours / OpenCV. On CUDA it adds the host-to-device copy time of the
frame and the throughput of :meth:`SphereFast.detect_batch`.

``--quick`` measures only the default detector of each arc length (``ring="auto"`` at
n = 9 and 12: the lens-shaped ring and the wider circle) on one VGA scene. Each row
announces itself on stderr as ``[i of N] ...``; the table goes to stdout.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import warp as wp

from .camera import EquidistantModel, load
from .camera.base import CameraModel
from .config import DetectorConfig
from .detector import SphereFast
from .evaluation.datasets import shared_datasets_dir
from .ring import build_lut
from .ring.cache_cli import format_size

#: Real images (name, calibration, image) under the shared data sets, when present.
REAL = [
    (
        "real 752x480 office (OCam)",
        "jingdongzhang-fisheye-752x480/calib_results.txt",
        "jingdongzhang-fisheye-752x480/images/m2.jpg",
    ),
    (
        "real 1440x1440 Kodak 235deg (OCam)",
        "kodak-pixpro-sp360/calib_results_kodak.txt",
        "kodak-pixpro-sp360/images/image2.jpg",
    ),
]

#: The sweep of a full run and of ``--quick``; a flag given on the command line beats both.
#: ``--help`` quotes their times on the 2-core sandbox (Intel Xeon, load 3-6 from other jobs,
#: 2026-12-15, --device cpu): full 4 min 16 s (its scenes rendered anew, Warp's kernels
#: already compiled); quick 1.4-5.5 s, 14 s with Warp's kernel cache empty.
FULL: dict[str, Any] = {
    "sizes": ["640x480", "1440x1440", "2048x2048"],
    "rings": ["auto", "circle", "constant"],
    "arcs": [9, 12],
    "repeat": 50,
    "batch": 32,
    "real": True,
}
QUICK: dict[str, Any] = {
    "sizes": ["640x480"],
    "rings": ["auto"],
    "arcs": [9, 12],
    "repeat": 10,
    "batch": 4,
    "real": False,
}


def _median_time(fn: Callable[[], Any], repeat: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def race(
    fns: dict[str, Callable[[], Any]], rounds: int, inner: int
) -> dict[str, tuple[float, float]]:
    """Median (wall, process CPU) seconds per call of each callable, run in turn within
    every round (so a loaded machine slows them alike). CPU time is the figure a loaded
    machine disturbs least. Used by the benchmarks that compare against OpenCV."""
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in fns}
    for fn in fns.values():
        fn()
    for _ in range(rounds):
        for name, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(inner):
                fn()
            times[name].append(
                ((time.perf_counter() - t0) / inner, (time.process_time() - c0) / inner)
            )
    return {
        k: (float(np.median([a for a, _ in v])), float(np.median([c for _, c in v])))
        for k, v in times.items()
    }


def synthetic_scene(size_hw: tuple[int, int], folder: Path | None) -> np.ndarray:
    """A checkerboard room through a 190-degree lens (cached as PNG in ``folder``)."""
    path = None if folder is None else folder / f"room_{size_hw[1]}x{size_hw[0]}.png"
    if path is not None and path.is_file():
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is not None and img.shape == size_hw:
            return img
    from .evaluation.render import render
    from .evaluation.scenes import checkerboard_room

    model = EquidistantModel.from_fov(190.0, size_hw=size_hw)
    view = render(
        model, checkerboard_room(seed=1), supersample=1, blur_sigma=0.8, noise_sigma=1.0, seed=1
    )
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), view.image)
    return view.image


#: A scene: its name and a function that loads (or renders) its camera model and image.
Scene = tuple[str, Callable[[], tuple[CameraModel, np.ndarray]]]


def scenes(sizes: list[tuple[int, int]], real: bool, folder: Path | None) -> list[Scene]:
    """The real images found (read now) and the synthetic rooms (rendered when loaded)."""
    out: list[Scene] = []
    shared = shared_datasets_dir() if real else None
    for name, calib, image in REAL if shared is not None else ():
        assert shared is not None
        img = cv2.imread(str(shared / image), cv2.IMREAD_GRAYSCALE)
        if img is not None:
            out.append((name, functools.partial(_real, shared / calib, img)))
    for h, w in sizes:
        out.append(
            (
                f"synthetic {w}x{h} room (equidistant 190deg)",
                functools.partial(_synthetic, (h, w), folder),
            )
        )
    return out


def _real(calib: Path, img: np.ndarray) -> tuple[CameraModel, np.ndarray]:
    return load(calib), img


def _synthetic(size_hw: tuple[int, int], folder: Path | None) -> tuple[CameraModel, np.ndarray]:
    return EquidistantModel.from_fov(190.0, size_hw=size_hw), synthetic_scene(size_hw, folder)


def _opencv_time(img: np.ndarray, t: int, repeat: int) -> tuple[float, int]:
    fd = cv2.FastFeatureDetector.create(t, True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)
    n = len(fd.detect(img))
    return _median_time(lambda: fd.detect(img), repeat), n


def _kernel_time(det: SphereFast, img: np.ndarray, repeat: int) -> float:
    """Median per-detection time of the kernels alone: on CUDA a captured graph of every
    kernel (score, NMS, merge, order, bearings) without the copies; on the CPU the whole
    detection less the image conversion."""
    cfg, stage = det._frame(())
    ws = det._workspace()
    if det.device == "cpu":
        gray = np.ascontiguousarray(img)
        return _median_time(lambda: det._run_cpu(ws, gray, None, cfg, stage), repeat)
    ws.image.assign(img)
    det._write_params(ws.params, cfg, stage, False)
    graph = det._capture(ws, stage, copies=False, spread=det._spread_plan(cfg, stage).mode != "top")
    return _event_time(lambda: wp.capture_launch(graph, stream=ws.stream), ws.stream, repeat)


def _event_time(fn: Callable[[], Any], stream: Any, repeat: int, inner: int = 20) -> float:
    for _ in range(3):
        fn()
    wp.synchronize_stream(stream)
    times = []
    for _ in range(max(3, repeat // inner)):
        e0 = wp.Event(stream.device, enable_timing=True)
        e1 = wp.Event(stream.device, enable_timing=True)
        stream.record_event(e0)
        for _ in range(inner):
            fn()
        stream.record_event(e1)
        wp.synchronize_event(e1)
        times.append(wp.get_event_elapsed_time(e0, e1) / 1e3 / inner)
    return float(np.median(times))


def _h2d_time(device: str, img: np.ndarray, repeat: int) -> float:
    host: Any = wp.array(img, dtype=wp.uint8, device="cpu", pinned=True)
    dev = wp.empty(img.shape, dtype=wp.uint8, device=device)
    stream = wp.get_stream(device)
    return _event_time(lambda: wp.copy(dev, host, stream=stream), stream, repeat)


def bench_one(
    name: str,
    model: CameraModel,
    img: np.ndarray,
    a: argparse.Namespace,
    device: str,
    progress: Callable[[str], None] = lambda _: None,
) -> list[dict[str, Any]]:
    """One row per ring and n on one image; ``progress`` is told of each row before it."""
    rows = []
    h, w = img.shape
    base = DetectorConfig.from_args(a)
    ocv_s, ocv_n = _opencv_time(img, base.threshold, a.repeat)
    h2d = _h2d_time(device, img, a.repeat) if device != "cpu" else None
    luts: dict[Any, tuple[Any, float]] = {}
    for ring_layout in a.rings:
        ring_name, _, layout = ring_layout.partition(":")
        for n in a.arcs:
            progress(f"{name}: ring {ring_layout}, n={n}")
            cfg = base.replace(ring=ring_name, n=n, layout=layout or base.layout)
            spec = cfg.ring_spec()  # "auto": the ring and radius the detector picks for n
            if spec not in luts:
                t0 = time.perf_counter()
                built = build_lut(
                    model, ring=spec.ring, rc=spec.rc, k=spec.k, layout=spec.layout, cache=False
                )
                luts[spec] = (built, time.perf_counter() - t0)
            lut, build_s = luts[spec]
            ring = spec.ring
            det = SphereFast(model, cfg, lut=lut, device=device)
            e2e = _median_time(functools.partial(det.detect, img), a.repeat)
            kps = det.detect(img)
            kern = _kernel_time(det, img, a.repeat)
            row = {
                "image": name,
                "size": f"{w}x{h}",
                "layout": lut.layout,
                "n": n,
                "ring": ring if ring_name != "auto" else f"auto={ring}",
                "lut_build_s": build_s,
                "lut_bytes": lut.nbytes,
                "lut_bytes_per_px": lut.bytes_per_pixel,
                "lut_max_error_px": lut.max_error_px,
                "kernel_s": kern,
                "detect_s": e2e,
                "keypoints": len(kps),
                "opencv_s": ocv_s,
                "opencv_keypoints": ocv_n,
                "ratio": e2e / ocv_s,
                "h2d_s": h2d,
            }
            if device != "cpu" and a.batch > 0:
                frames = [img] * a.batch
                det.detect_batch(frames)
                bt = _median_time(functools.partial(det.detect_batch, frames), 3, warmup=1)
                row["batch_fps"] = a.batch / bt
            rows.append(row)
            det.close()
    return rows


def _num(x: float | None, digits: int = 3) -> str:
    """A number for people: ``digits`` significant digits (``3.62``, ``17.6``), whole
    numbers from ``10**digits`` up (``2048``), ``1.8e-04`` below 0.001, ``n/a`` for None
    or NaN.

    Example:
        >>> [_num(v) for v in (3.61865234375, 17.619, 0.000177, 12.0, 2048.4, 0.0)]
        ['3.62', '17.6', '1.8e-04', '12.0', '2048', '0']
    """
    if x is None or not np.isfinite(x):
        return "n/a"
    if x == 0:
        return "0"
    mag = abs(x)
    if mag < 1e-3:
        return f"{x:.1e}"
    decimals = max(0, digits - 1 - int(np.floor(np.log10(mag))))
    return f"{x:.{decimals}f}"


def _fmt(rows: list[dict[str, Any]], device: str) -> str:
    cols = [
        "size",
        "ring",
        "layout",
        "n",
        "build s",
        "LUT B/px",
        "LUT",
        "kernel ms",
        "detect ms",
        "kps",
        "OpenCV ms",
        "ours/OCV",
    ]
    if device != "cpu":
        cols += ["H2D ms", "det/H2D", "batch fps"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    last = None
    for r in rows:
        if r["image"] != last:
            lines.append(f"| **{r['image']}** |" + " |" * (len(cols) - 1))
            last = r["image"]
        vals = [
            r["size"],
            r["ring"],
            r["layout"],
            str(r["n"]),
            _num(r["lut_build_s"], 2),
            _num(r["lut_bytes_per_px"], 2),
            format_size(r["lut_bytes"]),
            _num(r["kernel_s"] * 1e3),
            _num(r["detect_s"] * 1e3),
            str(r["keypoints"]),
            _num(r["opencv_s"] * 1e3),
            _num(r["ratio"]),
        ]
        if device != "cpu":
            vals += [
                _num(r["h2d_s"] * 1e3),
                _num(r["detect_s"] / r["h2d_s"]),
                _num(r.get("batch_fps"), 4),
            ]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines)


def machine(device: str) -> dict[str, Any]:
    info: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d"),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "device": device,
        "warp": wp.__version__,
        "opencv": cv2.__version__,
        "opencv_threads": cv2.getNumThreads(),
        "load_avg": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }
    try:
        with open("/proc/cpuinfo") as f:
            info["cpu"] = next(ln.split(":", 1)[1].strip() for ln in f if "model name" in ln)
    except (OSError, StopIteration):
        pass
    if device != "cpu":
        info["gpu"] = wp.get_device(device).name
    return info


def _size(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    return int(h or w), int(w)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``spherefast bench``: the detector's, then the sweep over rings and n."""
    p.conflict_handler = "resolve"  # the sweep's --ring/--rings and --n replace the detector's
    p.description = (
        "Speed and LUT memory against OpenCV FAST: one table row per image, ring and n. "
        "On a 2-core CPU shared with other jobs (this project's sandbox) the full CPU "
        "sweep takes about 4 to 5 minutes and --quick about 5 s (15 s on a first run, "
        "which also compiles Warp's kernels). Progress goes to stderr, the table to stdout."
    )
    p.add_argument("--device", default=None, help="cpu or cuda:0 (default: CUDA if present)")
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"a smoke run: the default detector (ring {QUICK['rings'][0]}) at n "
        f"{' and '.join(map(str, QUICK['arcs']))} on one {QUICK['sizes'][0]} "
        f"scene, {QUICK['repeat']} repeats, no real images; flags given beat "
        "it",
    )
    DetectorConfig.add_arguments(p, title="detector (every measured configuration)")
    group = p.add_argument_group("sweep (one row per ring and n)")
    group.add_argument(
        "--rings",
        "--ring",
        nargs="+",
        dest="rings",
        metavar="RING[:LAYOUT]",
        help=f"rings, e.g. auto shape constant:radial {_default('rings')}",
    )
    group.add_argument(
        "--n", nargs="+", type=int, dest="arcs", metavar="N", help=f"arc lengths {_default('arcs')}"
    )
    p.add_argument(
        "--sizes", nargs="*", metavar="WxH", help=f"synthetic scene sizes {_default('sizes')}"
    )
    p.add_argument(
        "--repeat",
        type=int,
        metavar="R",
        help=f"timed runs per figure (median) {_default('repeat')}",
    )
    p.add_argument(
        "--batch", type=int, metavar="B", help=f"frames for detect_batch (CUDA) {_default('batch')}"
    )
    p.add_argument(
        "--real",
        action=argparse.BooleanOptionalAction,
        default=None,
        help=f"also the real images of the shared data sets, when present {_default('real')}",
    )
    p.add_argument(
        "--scene-dir",
        default=None,
        help="cache of rendered scenes (PNG) [default: ~/.cache/spherefast/scenes]",
    )
    p.add_argument("--json", help="write every figure and the machine here")


def _default(name: str) -> str:
    def text(v: Any) -> str:
        if isinstance(v, bool):
            return "yes" if v else "no"
        return " ".join(map(str, v)) if isinstance(v, list) else str(v)

    return f"[default: {text(FULL[name])}; --quick: {text(QUICK[name])}]"


def sweep(a: argparse.Namespace) -> argparse.Namespace:
    """``a`` with every sweep flag not given filled from :data:`QUICK` or :data:`FULL`."""
    table = QUICK if a.quick else FULL
    return argparse.Namespace(
        **{**vars(a), **{k: v for k, v in table.items() if getattr(a, k, None) is None}}
    )


def _clock(t0: float) -> str:
    """Minutes:seconds since ``time.monotonic()`` was ``t0``."""
    s = int(time.monotonic() - t0)
    return f"{s // 60}:{s % 60:02d}"


def run(a: argparse.Namespace) -> int:
    from .device import resolve_device

    a = sweep(a)
    device = resolve_device(a.device)
    folder = Path(a.scene_dir) if a.scene_dir else Path.home() / ".cache" / "spherefast" / "scenes"
    todo = scenes([_size(s) for s in a.sizes], a.real, folder)
    total, done, t0 = len(todo) * len(a.rings) * len(a.arcs), 0, time.monotonic()

    def progress(what: str) -> None:
        nonlocal done
        done += 1
        print(f"[{done} of {total}] {what} ({_clock(t0)} elapsed)", file=sys.stderr, flush=True)

    rows: list[dict[str, Any]] = []
    for name, scene in todo:
        model, img = scene()
        rows.extend(bench_one(name, model, img, a, device, progress))
    print(f"bench: {len(rows)} rows in {_clock(t0)}", file=sys.stderr)
    info = machine(device)
    print(
        f"spherefast bench on {device} ({info.get('gpu', info['cpu'])}, {info['cores']} cores, "
        f"load {_num(info['load_avg'], 2)}), {info['date']}, warp {info['warp']}, "
        f"OpenCV {info['opencv']} ({info['opencv_threads']} threads)"
    )
    print(_fmt(rows, device))
    if a.json:
        Path(a.json).write_text(json.dumps({"machine": info, "rows": rows}, indent=1))
    return 0
