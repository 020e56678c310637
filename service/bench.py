"""``spherefast-service bench``: the service against in-process detect, on one machine.

For each frame size, with the same detector settings and device:

* in-process ``SphereFast.detect``: p50 / p99 time and serial throughput;
* ``spherefast-service serve`` in a subprocess on a loopback endpoint: request/reply
  round-trip p50 / p99 from one client, then throughput with 1, 4 and 8 clients (one
  session and one thread each), reported as a ratio of in-process throughput.

Printed, never asserted (targets: p50 <= in-process + 1 ms; 4 clients >= 90 %).
"""

from __future__ import annotations

import argparse
import json
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np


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
    p.add_argument("--sizes", default="640x480,1440x1440", help="WxH list, comma-separated")
    p.add_argument("--requests", type=int, default=200, help="timed requests per measurement")
    p.add_argument("--clients", default="1,4,8", help="client counts for throughput")
    p.add_argument("--device", default=None, help="Warp device (default: CUDA if present)")
    p.add_argument("--format", default="raw", choices=("raw", "png", "jpeg"))
    p.add_argument("--port", type=int, default=17447, help="loopback port of the service")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")


def _pct(times: list[float]) -> tuple[float, float]:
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
    p50, p99 = _pct(times)
    return {"p50_ms": p50, "p99_ms": p99, "fps": n / total, "device": det.device, "ref": ref}


def _start_service(calib: Path, port: int, device: str | None) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "spherefast_service.cli",
        "--log-level",
        "WARNING",
        "serve",
        "--camera",
        f"bench={calib}",
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--multicast-scouting",
        "off",
        "--request-queue",
        "64",
    ]
    if device:
        cmd += ["--device", device]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if line.strip() != "ready":
        proc.kill()
        raise RuntimeError(f"service did not start (exit {proc.wait()})")
    return proc


def _throughput(endpoint: str, img: np.ndarray, clients: int, n: int, fmt: str) -> float:
    from .client import DetectorClient

    sessions = [DetectorClient(endpoint, timeout=60) for _ in range(clients)]
    for c in sessions:
        c.detect("bench", img, format=fmt)
    per = max(1, n // clients)
    barrier = threading.Barrier(clients + 1)
    errors: queue.Queue = queue.Queue()

    def run(c: Any) -> None:
        barrier.wait()
        try:
            for _ in range(per):
                c.detect("bench", img, format=fmt)
        except Exception as exc:  # reported after the run
            errors.put(exc)

    threads = [threading.Thread(target=run, args=(c,)) for c in sessions]
    for t in threads:
        t.start()
    barrier.wait()
    start = time.perf_counter()
    for t in threads:
        t.join()
    total = time.perf_counter() - start
    for c in sessions:
        c.close()
    if not errors.empty():
        raise errors.get()
    return per * clients / total


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print the table."""
    from spherefast_warp import EquidistantModel

    from .client import DetectorClient

    results = []
    client_counts = [int(c) for c in args.clients.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            w, h = (int(v) for v in size.lower().split("x"))
            model = EquidistantModel.from_fov(190.0, size_hw=(h, w))
            calib = Path(tmp) / f"bench_{w}x{h}.json"
            calib.write_text(json.dumps(model.params()))
            img = noise_frame((h, w), 0)
            local = _in_process(model, img, args.device, args.requests)
            proc = _start_service(calib, args.port, args.device)
            endpoint = f"tcp/127.0.0.1:{args.port}"
            try:
                with DetectorClient(endpoint, timeout=60) as c:
                    got = c.detect("bench", img, format=args.format)
                    ref = local.pop("ref")
                    fields = ("xy", "bearings", "scores")
                    identical = all(
                        np.array_equal(getattr(got, f), getattr(ref, f)) for f in fields
                    )
                    for _ in range(10):
                        c.detect("bench", img, format=args.format)
                    rtt, service_detect = [], []
                    for _ in range(args.requests):
                        t = time.perf_counter()
                        kps = c.detect("bench", img, format=args.format)
                        rtt.append(time.perf_counter() - t)
                        service_detect.append(kps.timing["detect_s"])
                p50, p99 = _pct(rtt)
                fps = {
                    n: _throughput(endpoint, img, n, args.requests, args.format)
                    for n in client_counts
                }
            finally:
                proc.terminate()
                proc.wait(30)
            results.append(
                {
                    "size": f"{w}x{h}",
                    "device": local["device"],
                    "in_process": local,
                    "keypoints": len(ref),
                    "identical_to_in_process": identical,
                    "rtt_p50_ms": p50,
                    "rtt_p99_ms": p99,
                    "service_detect_p50_ms": _pct(service_detect)[0],
                    "throughput_fps": fps,
                    "throughput_ratio": {n: f / local["fps"] for n, f in fps.items()},
                }
            )
    _print(results, args.format)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


def _print(results: list[dict[str, Any]], fmt: str) -> None:
    print(f"spherefast-service bench (frames: {fmt}, loopback, service in a subprocess)")
    for r in results:
        loc = r["in_process"]
        same = "identical to" if r["identical_to_in_process"] else "DIFFERS from"
        print(f"\n{r['size']} on {r['device']}: {r['keypoints']} keypoints, {same} in-process")
        print(
            f"  in-process detect     p50 {loc['p50_ms']:8.3f} ms   p99 {loc['p99_ms']:8.3f} ms"
            f"   {loc['fps']:8.1f} fps"
        )
        print(
            f"  request/reply (1 cl.) p50 {r['rtt_p50_ms']:8.3f} ms   p99 {r['rtt_p99_ms']:8.3f} ms"
            f"   overhead p50 {r['rtt_p50_ms'] - loc['p50_ms']:+.3f} ms"
            f" (service-side detect p50 {r['service_detect_p50_ms']:.3f} ms)"
        )
        for n, fps in r["throughput_fps"].items():
            print(
                f"  throughput {n:2d} client(s) {fps:8.1f} fps = "
                f"{r['throughput_ratio'][n]:.2f} x in-process"
            )
