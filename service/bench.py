"""``spherefast-service bench``: the service against in-process detect, on one machine.

One run, same detector settings and device throughout:

1. the frame's host copies, counted and timed (:mod:`.bench_frame_path`);
2. in-process ``SphereFast.detect`` per frame size: p50 / p99, serial frames/s, and
   ``detect_batch`` of 8 frames;
3. a Zenoh router process, ``python -m spherefast_service.cli serve --device <dev>``
   (peer, connected to the router; one camera per frame size and the stream cameras),
   then for each size 1, 4 and 8 client processes (peers connected to the router, one
   request in flight each, back to back for ``--duration`` s): frames/s, round trip
   p50 / p99, error replies (the clients' and the service's counters);
4. the stream path: one process per camera publishing at ``--stream-fps`` for
   ``--stream-seconds`` and counting the results that come back; drops are frames sent
   without a result, and the service's own ``stream_dropped``.

Every target of issue 13 is printed with its measured figure and ``met`` / ``MISSED``;
``--json`` writes everything, after each stage (a run cut short keeps what it measured).
``--quick`` is a smoke run (small frames, two clients,
two cameras, about half a minute on a 2-core CPU). Printed, never asserted.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import queue
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

#: Full run; ``--quick`` replaces these.
FULL = {
    "sizes": "640x480,2048x2048",
    "clients": "1,4,8",
    "duration": 3.0,
    "stream_cameras": 8,
    "stream_fps": 60.0,
    "stream_seconds": 3.0,
    "stream_size": "640x480",
    "requests": 20000,
    "reps": 200,
}
QUICK = {
    "sizes": "160x120",
    "clients": "1,2",
    "duration": 1.0,
    "stream_cameras": 2,
    "stream_fps": 20.0,
    "stream_seconds": 1.0,
    "stream_size": "160x120",
    "requests": 200,
    "reps": 20,
}


def noise_frame(size_hw: tuple[int, int], seed: int) -> np.ndarray:
    """The benchmark's frame: seeded blurred noise as ``[H, W]`` uint8, with hundreds to
    thousands of corners (a reply heavy with keypoints, as from a textured scene).

    The service tests, the load test and the scale-out benchmark send the same frames.
    """
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, size_hw).astype(np.float32), (0, 0), 1.5)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``bench``."""
    p.add_argument("--quick", action="store_true", help="smoke run: small frames, few clients")
    p.add_argument("--sizes", help=f"WxH list (default {FULL['sizes']})")
    p.add_argument("--clients", help=f"client process counts (default {FULL['clients']})")
    p.add_argument("--duration", type=float, help="seconds per client measurement (default 3)")
    p.add_argument("--requests", type=int, help="at most this many requests per client process")
    p.add_argument("--reps", type=int, help="in-process detections timed per size")
    p.add_argument("--stream-cameras", type=int, help="stream cameras (default 8; 0: none)")
    p.add_argument("--stream-fps", type=float, help="frames/s per stream camera (default 60)")
    p.add_argument("--stream-seconds", type=float, help="stream run length (default 3)")
    p.add_argument("--stream-size", help="stream frames' WxH (default 640x480)")
    p.add_argument("--device", default=None, help="Warp device (default: CUDA if present)")
    p.add_argument("--format", default="raw", choices=("raw", "png", "jpeg"))
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    base = QUICK if args.quick else FULL
    given = {k: getattr(args, k) for k in base if getattr(args, k, None) is not None}
    return {**base, **given}


def _size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> ``(480, 640)`` (height, width)."""
    w, h = (int(v) for v in text.lower().split("x"))
    return h, w


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(times: list[float]) -> tuple[float, float]:
    if not times:
        return float("nan"), float("nan")
    ms = np.asarray(times) * 1e3
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def _in_process(model: Any, img: np.ndarray, device: str | None, n: int) -> dict[str, Any]:
    from spherefast_warp import SphereFast

    det = SphereFast(model, device=device)
    ref = det.detect(img)
    for _ in range(10):
        det.detect(img)
    times = []
    start = time.perf_counter()
    for _ in range(n):
        t = time.perf_counter()
        det.detect(img)
        times.append(time.perf_counter() - t)
    total = time.perf_counter() - start
    frames = [img] * 8
    det.detect_batch(frames)
    rounds = max(1, n // 8)
    t = time.perf_counter()
    for _ in range(rounds):
        det.detect_batch(frames)
    batch_fps = 8 * rounds / (time.perf_counter() - t)
    p50, p99 = _pct(times)
    det.close()
    return {
        "p50_ms": p50,
        "p99_ms": p99,
        "fps": n / total,
        "batch8_fps": batch_fps,
        "device": det.device,
        "keypoints": len(ref),
        "ref": ref,
    }


class _Processes:
    """The bench's child processes (spawn): started, awaited, always stopped."""

    def __init__(self) -> None:
        self.ctx = mp.get_context("spawn")
        self.out = self.ctx.Queue()
        self._procs: list[Any] = []

    def start(self, target: Any, *args: Any) -> None:
        p = self.ctx.Process(target=target, args=(*args, self.out), daemon=True)
        p.start()
        self._procs.append(p)

    def wait(self, kind: str, count: int, timeout: float) -> list[Any]:
        deadline = time.monotonic() + timeout
        got: list[Any] = []
        while len(got) < count:
            left = deadline - time.monotonic()
            try:
                what, value = self.out.get(timeout=max(0.01, min(left, 1.0)))
            except queue.Empty:
                if left <= 0 or not any(p.is_alive() for p in self._procs):
                    why = f"{count - len(got)} bench process(es) never reported {kind}"
                    raise RuntimeError(why) from None
                continue
            if what != kind:
                raise RuntimeError(f"a bench process reported {what!r} before {kind!r}")
            got.append(value)
        return got

    def stop(self) -> None:
        for p in self._procs:
            p.join(10)
            if p.is_alive():
                p.kill()
        self._procs.clear()


def _start_service(cameras: dict[str, Path], port: int, router: int, device: str | None):
    cmd = [
        sys.executable,
        "-m",
        "spherefast_service.cli",
        "--log-level",
        "WARNING",
        "serve",
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--connect",
        f"tcp/127.0.0.1:{router}",
        "--multicast-scouting",
        "off",
        "--request-queue",
        "64",
        "--no-auto-mask",  # the bench compares with in-process SphereFast(model)
    ]
    for cam, calib in cameras.items():
        cmd += ["--camera", f"{cam}={calib}"]
    if device:
        cmd += ["--device", device]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if line.strip() != "ready":
        proc.kill()
        raise RuntimeError(f"service did not start (exit {proc.wait()})")
    return proc


def _service_counters(client: Any, camera: str) -> dict[str, int]:
    return client.info(camera)["stats"]


def _counter_delta(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    keys = [k for k in after if k == "busy" or k.startswith(("errors.", "busy.", "stream_"))]
    return {k: after[k] - before.get(k, 0) for k in keys if after[k] - before.get(k, 0)}


def _clients(
    procs: _Processes,
    endpoint: str,
    camera: str,
    size_hw: tuple[int, int],
    n: int,
    s: dict[str, Any],
    fmt: str,
    control: Any,
) -> dict[str, Any]:
    from . import bench_workers

    start = procs.ctx.Event()
    for _ in range(n):
        procs.start(
            bench_workers.request_client,
            endpoint,
            camera,
            size_hw,
            fmt,
            s["duration"],
            s["requests"],
            start,
        )
    try:
        procs.wait("ready", n, 300)
        before = _service_counters(control, camera)
        start.set()
        done = procs.wait("done", n, s["duration"] + 300)
        after = _service_counters(control, camera)
    finally:
        procs.stop()
    latencies = [t for d in done for t in d["latencies_s"]]
    errors: dict[str, int] = {}
    for d in done:
        for code, k in d["errors"].items():
            errors[code] = errors.get(code, 0) + k
    p50, p99 = _pct(latencies)
    service = {
        f"{k[:-2]}_p50_ms": _pct([t for d in done for t in d["service"][k]])[0]
        for k in ("total_s", "queue_s", "detect_s")
    }
    return {
        "clients": n,
        "answered": len(latencies),
        "fps": sum(len(d["latencies_s"]) / d["wall_s"] for d in done),
        "p50_ms": p50,
        "p99_ms": p99,
        "service": service,
        "client_errors": errors,
        "service_errors": _counter_delta(before, after),
    }


def _stream(
    procs: _Processes,
    endpoint: str,
    cameras: list[str],
    size_hw: tuple[int, int],
    s: dict[str, Any],
    control: Any,
) -> dict[str, Any]:
    from . import bench_workers

    start = procs.ctx.Event()
    for cam in cameras:
        procs.start(
            bench_workers.stream_camera,
            endpoint,
            cam,
            size_hw,
            s["stream_fps"],
            s["stream_seconds"],
            start,
        )
    try:
        procs.wait("ready", len(cameras), 300)
        before = {c: _service_counters(control, c) for c in cameras}
        start.set()
        done = procs.wait("done", len(cameras), s["stream_seconds"] + 300)
        after = {c: _service_counters(control, c) for c in cameras}
    finally:
        procs.stop()
    sent, received = sum(d["sent"] for d in done), sum(d["received"] for d in done)
    p50, p99 = _pct([t for d in done for t in d["latencies_s"]])
    return {
        "cameras": len(cameras),
        "fps_per_camera": s["stream_fps"],
        "seconds": s["stream_seconds"],
        "size": f"{size_hw[1]}x{size_hw[0]}",
        "sent": sent,
        "received": received,
        "dropped": sent - received,
        "service_stream_dropped": sum(
            after[c].get("stream_dropped", 0) - before[c].get("stream_dropped", 0) for c in cameras
        ),
        "latency_p50_ms": p50,
        "latency_p99_ms": p99,
        "publish_late_max_ms": 1e3 * max(d["publish_late_max_s"] for d in done),
    }


def run(args: argparse.Namespace) -> int:
    """Run the benchmark, print the figures and the targets (0: it ran; not a verdict)."""
    from spherefast_warp import EquidistantModel

    from . import bench_frame_path, bench_workers
    from .client import DetectorClient

    s = _settings(args)
    sizes = [_size(t) for t in s["sizes"].split(",")]
    stream_hw = _size(s["stream_size"])
    counts = [int(c) for c in s["clients"].split(",")]
    report: dict[str, Any] = {
        "quick": bool(args.quick),
        "settings": s,
        "format": args.format,
        "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "topology": "a router process; the service and the clients are peers connected to it",
        "sizes": [],
        "stream": None,
    }

    def stage_done() -> None:  # a run cut short (a timeout) keeps what it measured
        report["targets"] = targets(report)
        if args.json:
            Path(args.json).write_text(json.dumps(report, indent=2) + "\n")

    report["frame_path"] = bench_frame_path.measure([(480, 640), (2048, 2048)], args.device)
    models = {hw: EquidistantModel.from_fov(190.0, size_hw=hw) for hw in {*sizes, stream_hw}}
    local = {
        hw: _in_process(models[hw], noise_frame(hw, 0), args.device, s["reps"]) for hw in sizes
    }
    report["device"] = next(iter(local.values()))["device"]
    _print_head(report)
    stage_done()
    router_port, service_port = _free_port(), _free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    routers, procs, service = _Processes(), _Processes(), None
    stop = routers.ctx.Event()
    with tempfile.TemporaryDirectory() as tmp:
        calib = {}
        for hw, model in models.items():
            calib[hw] = Path(tmp) / f"lens_{hw[1]}x{hw[0]}.json"
            calib[hw].write_text(json.dumps(model.params()))
        cams = {f"bench{w}x{h}": calib[(h, w)] for h, w in sizes}
        streams = [f"stream{i}" for i in range(s["stream_cameras"])]
        cams.update({c: calib[stream_hw] for c in streams})
        try:
            routers.start(bench_workers.router, router_port, stop)
            routers.wait("ready", 1, 60)
            service = _start_service(cams, service_port, router_port, args.device)
            with DetectorClient(endpoint, timeout=60) as control:
                for hw in sizes:
                    cam = f"bench{hw[1]}x{hw[0]}"
                    got = control.detect(cam, noise_frame(hw, 0), format=args.format)
                    ref = local[hw].pop("ref")
                    same = all(
                        np.array_equal(getattr(got, f), getattr(ref, f))
                        for f in ("xy", "bearings", "scores")
                    )
                    result: dict[str, Any] = {
                        "size": f"{hw[1]}x{hw[0]}",
                        "in_process": local[hw],
                        "identical_to_in_process": same,
                        "runs": [],
                    }
                    report["sizes"].append(result)
                    for n in counts:
                        result["runs"].append(
                            _clients(procs, endpoint, cam, hw, n, s, args.format, control)
                        )
                        stage_done()
                    _print_size(result)
                if streams:
                    report["stream"] = _stream(procs, endpoint, streams, stream_hw, s, control)
                    stage_done()
                    _print_stream(report["stream"])
        finally:
            procs.stop()
            if service is not None:
                service.terminate()
                service.wait(30)
            stop.set()
            routers.stop()
    stage_done()
    _print_targets(report["targets"])
    return 0


def _target(text: str, where: str, measured: float, unit: str, met: bool) -> dict[str, Any]:
    return {"target": text, "where": where, "measured": measured, "unit": unit, "met": met}


def targets(report: dict[str, Any]) -> list[dict[str, Any]]:
    """Issue 13's service targets with the figures of this run. They are set for
    640x480 frames and 8 clients on the GPU host; a run of other sizes or client counts
    (``--quick``) is checked on its nearest ones, and says which it used."""
    out = []
    sizes = {r["size"]: r for r in report["sizes"]}
    size = "640x480" if "640x480" in sizes else next(iter(sizes), None)
    if size is not None and sizes[size]["runs"]:
        r = sizes[size]
        runs = {x["clients"]: x for x in r["runs"]}
        one, many = runs.get(1, runs[min(runs)]), runs.get(8, runs[max(runs)])
        overhead = one["p50_ms"] - r["in_process"]["p50_ms"]
        at = f"{size}, {many['clients']} clients"
        errors = sum(many["client_errors"].values()) + sum(
            v for k, v in many["service_errors"].items() if k == "busy" or k.startswith("errors.")
        )
        out += [
            _target(
                "round trip p50 <= in-process detect p50 + 0.5 ms",
                f"{size}, {one['clients']} client",
                overhead,
                "ms over in-process",
                overhead <= 0.5,
            ),
            _target(">= 1,000 frames/s", at, many["fps"], "frames/s", many["fps"] >= 1000),
            _target("p99 <= 10 ms", at, many["p99_ms"], "ms", many["p99_ms"] <= 10.0),
            _target("no error replies", at, errors, "error replies", errors == 0),
        ]
    st = report.get("stream")
    if st:
        where = f"{st['cameras']} cameras x {st['fps_per_camera']:g} fps, {st['size']}"
        lost = max(st["dropped"], st["service_stream_dropped"])
        out.append(_target("stream drops nothing", where, lost, "frames dropped", lost == 0))
    return out


def _print_head(report: dict[str, Any]) -> None:
    from . import bench_frame_path

    quick = " --quick (a smoke run: the targets are for the GPU host)" if report["quick"] else ""
    print(
        f"spherefast-service bench on {report['device']}, frames {report['format']}; "
        f"{report['topology']}{quick}"
    )
    print(f"{report['date_utc']} UTC\n")
    bench_frame_path.print_table(report["frame_path"])


def _print_size(r: dict[str, Any]) -> None:
    loc = r["in_process"]
    same = "identical to" if r["identical_to_in_process"] else "DIFFERS from"
    print(
        f"\n{r['size']}: {loc['keypoints']} keypoints; the service's result is {same} "
        f"in-process detect"
    )
    print(
        f"  in-process detect   p50 {loc['p50_ms']:8.3f} ms   p99 {loc['p99_ms']:8.3f} ms"
        f"   {loc['fps']:8.1f} frames/s; detect_batch(8) {loc['batch8_fps']:8.1f} "
        "frames/s"
    )
    print(
        f"  {'clients':>8} {'frames/s':>10} {'p50 ms':>9} {'p99 ms':>9}   service p50 ms: "
        "total (queue, detect)   errors (client; service)"
    )
    for x in r["runs"]:
        sv = x["service"]
        service = f"{sv['total_p50_ms']:8.3f} ({sv['queue_p50_ms']:.3f}, {sv['detect_p50_ms']:.3f})"
        errors = f"{x['client_errors'] or 'none'}; {x['service_errors'] or 'none'}"
        figures = f"{x['fps']:>10.1f} {x['p50_ms']:>9.3f} {x['p99_ms']:>9.3f}"
        print(f"  {x['clients']:>8} {figures}   {service}   {errors}")


def _print_stream(st: dict[str, Any]) -> None:
    print(
        f"\nstream: {st['cameras']} cameras x {st['fps_per_camera']:g} fps x "
        f"{st['seconds']:g} s ({st['size']}): sent {st['sent']}, results {st['received']}, "
        f"dropped {st['dropped']} (service's count {st['service_stream_dropped']}); "
        f"publish to result p50 {st['latency_p50_ms']:.2f} ms, p99 "
        f"{st['latency_p99_ms']:.2f} ms"
    )


def _print_targets(found: list[dict[str, Any]]) -> None:
    print("\ntargets (issue 13, service on the GPU host):")
    for t in found:
        verdict = "met   " if t["met"] else "MISSED"
        value = f"{t['measured']:.3f}" if isinstance(t["measured"], float) else t["measured"]
        print(f"  {verdict}  {t['target']} ({t['where']}): {value} {t['unit']}")
