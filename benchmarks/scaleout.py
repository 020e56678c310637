"""Scale-out: N service instances, one per device, behind a router, loaded by client processes.

Topology (all on loopback, bounded in count and time)::

    client processes ─┐                      ┌─ serve --instance sf0 --device DEV_0 --camera cam0=
    (mode client)     ├─ router session (this ─┼─ serve --instance sf1 --device DEV_1 --camera cam1=
                      ┘  process, mode router) └─ ...

Each instance serves its own camera(s) (disjoint sets) and connects to the router in
client mode; each client process sends ``--requests`` requests to one camera, round-robin
over all cameras, one in flight at a time. The load grows with N (``--clients-per-instance``
clients per instance), so perfect scaling doubles the throughput from N=1 to N=2.

Reported per N (1 and all devices): frames detected per second (aggregate), keypoints per
second, p50 / p99 latency, and the scaling efficiency ``throughput_N / (N x throughput_1)``.

    python benchmarks/scaleout.py --devices cpu,cpu
    python benchmarks/scaleout.py --devices cuda:0,cuda:1,cuda:2,cuda:3 --json scaleout.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from load_test import ServiceProcess  # noqa: E402  (it puts tests/, the loopback rig, on sys.path)
from loopback import endpoint, free_port, noise_frame, router_session  # noqa: E402

from spherefast_warp import EquidistantModel  # noqa: E402


@dataclass
class ScaleResult:
    """One topology's figures."""

    n: int
    devices: list[str]
    clients: int
    requests: int
    answered: int
    errors: int
    wall_s: float
    frames_per_s: float
    keypoints_per_s: float
    p50_ms: float
    p99_ms: float


def _client_process(
    router: str,
    camera: str,
    size_hw: tuple[int, int],
    seed: int,
    requests: int,
    timeout: float,
    start: mp.Event,
    out: mp.Queue,
) -> None:
    from spherefast_service.client import DetectorClient, ServiceError
    from spherefast_service.codec import RAW_ENCODING, encode_raw_frame

    payloads = [encode_raw_frame(noise_frame(size_hw, seed + k)) for k in range(4)]
    lat, kps, errors = [], 0, 0
    with DetectorClient(router, mode="client", timeout=timeout) as c:
        len(
            c.detect(camera, payloads[0], encoding=RAW_ENCODING)
        )  # connected and routed before the clock starts
        out.put(("ready", camera))
        start.wait(60)
        for i in range(requests):
            t0 = time.perf_counter()
            try:
                kps += len(c.detect(camera, payloads[i % 4], encoding=RAW_ENCODING))
                lat.append(time.perf_counter() - t0)
            except ServiceError:
                errors += 1
    out.put(("done", (lat, kps, errors, time.perf_counter())))


def run_topology(
    devices: list[str],
    *,
    cameras_per_instance: int,
    clients_per_instance: int,
    requests: int,
    size_hw: tuple[int, int],
    timeout: float,
    workdir: Path,
) -> ScaleResult:
    """Start the router, ``len(devices)`` instances and the clients; measure; tear down."""
    n = len(devices)
    model = EquidistantModel.from_fov(185.0, size_hw=size_hw)
    calib = workdir / "equidistant.json"
    calib.write_text(json.dumps(model.params()))
    port = free_port()
    router = router_session(port)
    services: list[ServiceProcess] = []
    procs: list[mp.Process] = []
    try:
        cameras = []
        for i, dev in enumerate(devices):
            mine = [f"cam{i}_{j}" for j in range(cameras_per_instance)]
            cameras += mine
            args = [
                "--log-level",
                "ERROR",
                "serve",
                "--mode",
                "client",
                "--connect",
                endpoint(port),
                "--multicast-scouting",
                "off",
                "--instance",
                f"sf{i}",
                "--device",
                dev,
            ]
            for cam in mine:
                args += ["--camera", f"{cam}={calib}"]
            services.append(ServiceProcess(args))
        for s in services:
            s.wait_ready(120)
        ctx = mp.get_context("spawn")
        start, out = ctx.Event(), ctx.Queue()
        clients = n * clients_per_instance
        for k in range(clients):
            cam = cameras[k % len(cameras)]
            p = ctx.Process(
                target=_client_process,
                daemon=True,
                args=(endpoint(port), cam, size_hw, 100 * k, requests, timeout, start, out),
            )
            p.start()
            procs.append(p)
        deadline = time.monotonic() + 120
        for _ in range(clients):
            kind, _ = out.get(timeout=max(1.0, deadline - time.monotonic()))
            assert kind == "ready"
        t0 = time.perf_counter()
        start.set()
        results = [out.get(timeout=requests * timeout + 60)[1] for _ in range(clients)]
        wall = max(r[3] for r in results) - t0
    finally:
        for p in procs:
            p.join(10)
            if p.is_alive():
                p.kill()
        for s in services:
            s.stop()
        router.close()
    lat = np.concatenate([np.asarray(r[0]) for r in results]) * 1e3
    return ScaleResult(
        n=n,
        devices=devices,
        clients=clients,
        requests=clients * requests,
        answered=int(lat.size),
        errors=sum(r[2] for r in results),
        wall_s=wall,
        frames_per_s=lat.size / wall,
        keypoints_per_s=sum(r[1] for r in results) / wall,
        p50_ms=float(np.percentile(lat, 50)),
        p99_ms=float(np.percentile(lat, 99)),
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--devices",
        default="cpu,cpu",
        help="one instance per entry, e.g. cuda:0,cuda:1 (or cpu,cpu: N instances on the CPU)",
    )
    p.add_argument("--cameras-per-instance", type=int, default=1)
    p.add_argument("--clients-per-instance", type=int, default=2)
    p.add_argument("--requests", type=int, default=200, help="per client process")
    p.add_argument("--size", default="640x480", help="frame WIDTHxHEIGHT")
    p.add_argument("--timeout", type=float, default=10.0, help="per request, seconds")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    devices = [d.strip() for d in args.devices.split(",") if d.strip()]
    w, h = (int(v) for v in args.size.lower().split("x"))
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for subset in [devices[:1], devices] if len(devices) > 1 else [devices]:
            runs.append(
                run_topology(
                    subset,
                    cameras_per_instance=args.cameras_per_instance,
                    clients_per_instance=args.clients_per_instance,
                    requests=args.requests,
                    size_hw=(h, w),
                    timeout=args.timeout,
                    workdir=Path(tmp),
                )
            )
    print(
        f"{'N':>2} {'devices':<24} {'clients':>7} {'answered':>9} {'frames/s':>9} "
        f"{'kpts/s':>10} {'p50 ms':>7} {'p99 ms':>7}"
    )
    for r in runs:
        print(
            f"{r.n:>2} {','.join(r.devices):<24} {r.clients:>7} {r.answered:>5}/{r.requests:<4}"
            f"{r.frames_per_s:>9.1f} {r.keypoints_per_s:>10.0f} {r.p50_ms:>7.1f} "
            f"{r.p99_ms:>7.1f}"
        )
    eff = None
    if len(runs) == 2:
        eff = runs[1].frames_per_s / (runs[1].n * runs[0].frames_per_s)
        print(f"scaling efficiency (throughput N / (N x throughput 1)): {eff:.2f}")
    if args.json:
        Path(args.json).write_text(
            json.dumps({"runs": [asdict(r) for r in runs], "efficiency": eff}, indent=2) + "\n"
        )
    return 0 if all(r.answered == r.requests and not r.errors for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
