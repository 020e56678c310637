"""Load test of the detection service on loopback: many clients, two cameras, a stream.

Starts ``spherefast-service serve`` in a subprocess (two small cameras, CPU by default),
then runs ``--clients`` request clients of ``--requests`` requests each, alternating
cameras, while one publisher streams frames at ``--fps`` to camera ``front`` and a
subscriber counts the keypoints that come back. A known share of requests is hostile
(every ``--bad-every``-th a truncated frame, another a frame of the wrong size) so the
error path runs under load too; those must come back as exactly that many error replies.
With ``--greedy N`` one more client (one session) keeps N requests in flight on ``front``
all along (issue 17, item 13: it must not starve the others, whose only error replies
must still be the hostile frames').

Reported: requests answered / sent, error replies by code, p50 / p99 / max latency of the
good requests, the service's resident memory over the run (growth after warm-up and the
fitted slope per request: a leak of one frame per request would be ~77 KB a request) and
the stream's frames published / reaching the service / dropped by it / delivered back.

    python benchmarks/load_test.py                    # 8 clients x 500 requests + 60 fps
    python benchmarks/load_test.py --clients 2 --requests 50 --json load.json
    python benchmarks/load_test.py --clients 4 --requests 100 --greedy 16   # fair share

Bounded in count and time: every request has a timeout, the run a deadline (``--deadline``).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import queue
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the loopback rig
from loopback import (  # noqa: E402
    DEMO_CAMERAS_HW,
    ServiceProcess,
    endpoint,
    free_port,
    noise_frame,
    write_demo_cameras,
)

from spherefast_service.client import DetectorClient, ServiceError  # noqa: E402
from spherefast_service.codec import RAW_ENCODING, encode_raw_frame  # noqa: E402

# Service process ---------------------------------------------------------------------


def rss_bytes(pid: int) -> int:
    """Resident set size of process ``pid`` (Linux ``/proc``), bytes."""
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


def serve_args(
    calibs: dict[str, Path], port: int, device: str = "cpu", *extra: str, log_level: str = "ERROR"
) -> list[str]:
    """Arguments of ``serve`` for ``calibs`` on loopback ``port``, then ``extra``."""
    args = ["--log-level", log_level, "serve", "--listen", endpoint(port)]
    args += ["--multicast-scouting", "off", "--device", device, "--no-auto-mask"]
    for cam, path in calibs.items():
        args += ["--camera", f"{cam}={path}"]
    return [*args, *extra]


# The load --------------------------------------------------------------------------------


@dataclass
class LoadReport:
    """What :func:`run_load` measured (every count exact, every time in milliseconds)."""

    clients: int
    requests_per_client: int
    fps: float
    sent: int = 0
    answered: int = 0
    ok: int = 0
    errors_by_code: dict[str, int] = field(default_factory=dict)
    expected_errors: dict[str, int] = field(default_factory=dict)
    wrong_results: int = 0
    latency_ms: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0
    requests_per_s: float = 0.0
    rss_mb: dict[str, float] = field(default_factory=dict)
    rss_slope_bytes_per_request: float = 0.0
    rss_series: list[tuple[int, float]] = field(default_factory=list)
    stream: dict[str, int] = field(default_factory=dict)
    greedy: dict[str, object] = field(default_factory=dict)

    def lines(self) -> list[str]:
        lat = self.latency_ms
        hog = self.greedy
        greedy = (
            [
                f"greedy client: {hog['in_flight']} in flight on front, answered {hog['ok']}, "
                f"errors {hog['errors'] or '{}'}; the service's busy replies {hog['busy']} "
                f"(to queued requests that gave their slot up: {hog['busy_evicted']})"
            ]
            if hog
            else []
        )
        return [
            f"clients x requests: {self.clients} x {self.requests_per_client}, "
            f"stream {self.fps:g} fps on front, {self.wall_s:.1f} s, "
            f"{self.requests_per_s:.0f} requests/s",
            f"answered / sent: {self.answered} / {self.sent} "
            f"({self.ok} keypoints, {self.wrong_results} wrong)",
            f"error replies by code: {self.errors_by_code or '{}'} "
            f"(expected {self.expected_errors or '{}'})",
            f"latency p50 / p99 / max: {lat['p50']:.1f} / {lat['p99']:.1f} / {lat['max']:.1f} ms",
            f"service RSS: start {self.rss_mb['start']:.1f} MB, after warm-up "
            f"{self.rss_mb['warm']:.1f} MB, at 10 % of the requests "
            f"{self.rss_mb['at_10pct']:.1f} MB, end {self.rss_mb['end']:.1f} MB, peak "
            f"{self.rss_mb['peak']:.1f} MB; growth over the last 90 % "
            f"{self.rss_mb['growth']:+.1f} MB, slope over the second half "
            f"{self.rss_slope_bytes_per_request:+.0f} B/request",
            "service RSS (MB) by requests done: "
            + ", ".join(f"{n}: {mb:.0f}" for n, mb in self.rss_series),
            "stream frames: published {published}, reached the service {received}, dropped "
            "by the service {dropped_by_service}, lost before it {lost_in_transport}, "
            "keypoints delivered {delivered}".format(**self.stream),
            *greedy,
        ]


def _bad_frame(good: bytes) -> bytes:
    return good[: len(good) // 2]  # a truncated protobuf: bad_frame


def run_load(
    *,
    clients: int = 8,
    requests: int = 500,
    fps: float = 60.0,
    bad_every: int = 50,
    timeout: float = 10.0,
    deadline_s: float = 600.0,
    device: str = "cpu",
    workdir: Path | None = None,
    greedy: int = 0,
) -> LoadReport:
    """Run the load against a fresh service subprocess and measure it.

    Args:
        clients: request clients (each its own Zenoh session and thread, one request in
            flight at a time).
        requests: requests per client, alternating cameras.
        fps: rate of the stream publisher on camera ``front`` (0: no stream).
        bad_every: every ``bad_every``-th request of a client is a truncated frame and the
            one half-way between a frame of the other camera's size (0: none).
        timeout: per-request timeout, seconds.
        deadline_s: the whole run's bound; clients stop sending past it.
        device: the service's ``--device``.
        workdir: where calibrations go (default: a temporary folder).
        greedy: requests one more client (one session, that many threads) keeps in flight
            on ``front`` while the others run (0: none).
    """
    tmp = tempfile.TemporaryDirectory() if workdir is None else None
    folder = Path(tmp.name) if tmp else Path(workdir)
    try:
        calibs = write_demo_cameras(folder)
        port = free_port()
        with ServiceProcess(serve_args(calibs, port, device)) as svc:
            svc.wait_ready()
            return _drive(svc, port, clients, requests, fps, bad_every, timeout, deadline_s, greedy)
    finally:
        if tmp:
            tmp.cleanup()


def _drive(
    svc: ServiceProcess,
    port: int,
    clients: int,
    requests: int,
    fps: float,
    bad_every: int,
    timeout: float,
    deadline_s: float,
    greedy: int = 0,
) -> LoadReport:
    report = LoadReport(clients=clients, requests_per_client=requests, fps=fps)
    cams = sorted(DEMO_CAMERAS_HW)
    pool = {
        c: [noise_frame(DEMO_CAMERAS_HW[c], 10 * k + i) for i in range(4)]
        for k, c in enumerate(cams)
    }
    payloads = {c: [encode_raw_frame(im) for im in ims] for c, ims in pool.items()}
    counts = {c: [None] * 4 for c in cams}  # keypoint counts of each image, from warm-up
    report.rss_mb["start"] = rss_bytes(svc.pid) / 2**20

    with DetectorClient(endpoint(port), timeout=timeout) as warm:
        for _ in range(5):
            for c in cams:
                for i, p in enumerate(payloads[c]):
                    counts[c][i] = len(warm.detect(c, p, encoding=RAW_ENCODING))
    report.rss_mb["warm"] = rss_bytes(svc.pid) / 2**20

    plan: list[list[tuple[str, bytes, str | None, int]]] = []
    for w in range(clients):
        mine = []
        for i in range(requests):
            cam = cams[(w + i) % 2]
            k = (w * 7 + i) % 4
            if bad_every and i % bad_every == bad_every - 1:
                mine.append((cam, _bad_frame(payloads[cam][k]), "bad_frame", -1))
            elif bad_every and i % bad_every == bad_every // 2:
                other = cams[1 - cams.index(cam)]
                mine.append((cam, payloads[other][k], "size_mismatch", -1))
            else:
                mine.append((cam, payloads[cam][k], None, counts[cam][k]))
        plan.append(mine)
    report.expected_errors = dict(
        collections.Counter(code for mine in plan for _, _, code, _ in mine if code)
    )

    done = [0]
    done_lock = threading.Lock()
    results: queue.Queue[tuple[str | None, str | None, float, bool]] = queue.Queue()
    stop = threading.Event()
    deadline = time.monotonic() + deadline_s

    def client_loop(w: int) -> None:
        with DetectorClient(endpoint(port), timeout=timeout) as c:
            for cam, payload, want_code, want_n in plan[w]:
                if time.monotonic() > deadline:
                    break
                t0 = time.perf_counter()
                try:
                    n = len(c.detect(cam, payload, encoding=RAW_ENCODING))
                    got = (None, want_code, time.perf_counter() - t0, n == want_n)
                except ServiceError as exc:
                    got = (exc.code, want_code, time.perf_counter() - t0, exc.code == want_code)
                results.put(got)
                with done_lock:
                    done[0] += 1

    samples: list[tuple[int, int]] = []

    def sample_memory() -> None:
        while not stop.wait(0.2):
            with done_lock:
                n = done[0]
            samples.append((n, rss_bytes(svc.pid)))

    stream = {"published": 0}
    delivered: collections.Counter[str] = collections.Counter()

    def publish_loop(pub: DetectorClient) -> None:
        period = 1.0 / fps
        tick = time.perf_counter()
        k = 0
        while not stop.is_set():
            pub.publish("front", payloads["front"][k % 4], encoding=RAW_ENCODING)
            stream["published"] += 1
            k += 1
            tick += period
            stop.wait(max(0.0, tick - time.perf_counter()))  # pacing, not synchronisation

    hogged: collections.Counter[str] = collections.Counter()
    hog_lock = threading.Lock()

    def hog_loop(hog: DetectorClient) -> None:  # one of the greedy client's threads
        while not stop.is_set():
            try:
                hog.detect("front", payloads["front"][0], encoding=RAW_ENCODING)
                code = "ok"
            except ServiceError as exc:
                code = exc.code
            with hog_lock:
                hogged[code] += 1

    with (
        DetectorClient(endpoint(port), timeout=timeout) as pub,
        DetectorClient(endpoint(port), timeout=timeout) as hog,
    ):
        sub = pub.subscribe("front", lambda kps: delivered.update(["front"]))
        before = pub.info("front")["stats"]
        threads = [threading.Thread(target=sample_memory, daemon=True)]
        if fps > 0:
            threads.append(threading.Thread(target=publish_loop, args=(pub,), daemon=True))
        threads += [threading.Thread(target=hog_loop, args=(hog,)) for _ in range(greedy)]
        workers = [threading.Thread(target=client_loop, args=(w,)) for w in range(clients)]
        t_start = time.perf_counter()
        for t in threads + workers:
            t.start()
        for t in workers:
            t.join(max(1.0, deadline - time.monotonic() + timeout + 5))
        report.wall_s = time.perf_counter() - t_start
        stop.set()
        for t in threads:
            t.join(timeout + 5)

        # Results of the last published frames are still on their way: wait (bounded)
        # until every frame the service kept has come back.
        def stream_counts(stats: dict[str, int]) -> tuple[int, int]:
            return (
                stats.get("stream_frames", 0) - before.get("stream_frames", 0),
                stats.get("stream_dropped", 0) - before.get("stream_dropped", 0),
            )

        give_up = time.monotonic() + 10
        while True:
            after = pub.info("front")["stats"]
            received, dropped = stream_counts(after)
            drained = delivered["front"] >= received - dropped and not after["pending_stream"]
            if drained or time.monotonic() > give_up:
                break
            time.sleep(0.05)
        sub.close()
        if greedy:
            report.greedy = {
                "in_flight": greedy,
                "ok": hogged["ok"],
                "errors": {k: v for k, v in hogged.items() if k != "ok"},
                "busy": after.get("busy", 0) - before.get("busy", 0),
                "busy_evicted": after.get("busy.evicted", 0) - before.get("busy.evicted", 0),
            }
    report.rss_mb["end"] = rss_bytes(svc.pid) / 2**20

    outcomes = [results.get_nowait() for _ in range(results.qsize())]
    report.sent = sum(len(m) for m in plan)
    report.answered = sum(1 for code, *_ in outcomes if code != "timeout")
    report.ok = sum(1 for code, *_ in outcomes if code is None)
    report.errors_by_code = dict(collections.Counter(code for code, *_ in outcomes if code))
    report.wrong_results = sum(1 for *_, right in outcomes if not right)
    lat = np.array([dt for code, want, dt, _ in outcomes if code is None and want is None]) * 1e3
    if lat.size:
        report.latency_ms = {
            "p50": float(np.percentile(lat, 50)),
            "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max()),
        }
    report.requests_per_s = len(outcomes) / report.wall_s
    rss = np.array([r for _, r in samples], float)
    n_done = np.array([n for n, _ in samples], float)
    step = max(1, len(samples) // 10)
    report.rss_series = [(n, round(r / 2**20, 1)) for n, r in samples[::step]]
    report.rss_mb["peak"] = float(rss.max() / 2**20) if rss.size else report.rss_mb["end"]
    # Sessions, shared-memory pools and per-thread buffers are set up in the first
    # requests; a leak is growth after that, over the remaining 90 %.
    tenth = next((r for n, r in samples if n >= 0.1 * len(outcomes)), rss[-1] if rss.size else 0)
    report.rss_mb["at_10pct"] = float(tenth / 2**20)
    report.rss_mb["growth"] = report.rss_mb["end"] - report.rss_mb["at_10pct"]
    # Fit over the second half of the run: the allocator's arenas fill in the first.
    half = n_done >= 0.5 * len(outcomes)
    if half.sum() >= 3 and np.ptp(n_done[half]) > 0:
        report.rss_slope_bytes_per_request = float(np.polyfit(n_done[half], rss[half], 1)[0])
    report.stream = {
        "published": stream["published"],
        "received": received,
        "dropped_by_service": dropped,
        "lost_in_transport": stream["published"] - received,
        "delivered": delivered["front"],
    }
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--requests", type=int, default=500, help="per client")
    p.add_argument("--fps", type=float, default=60.0, help="stream rate on front (0: none)")
    p.add_argument("--bad-every", type=int, default=50)
    p.add_argument("--timeout", type=float, default=10.0, help="per request, seconds")
    p.add_argument("--deadline", type=float, default=600.0, help="whole run, seconds")
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--greedy",
        type=int,
        default=0,
        metavar="N",
        help="one more client keeping N requests in flight on front",
    )
    p.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    args = p.parse_args(argv)
    report = run_load(
        clients=args.clients,
        requests=args.requests,
        fps=args.fps,
        bad_every=args.bad_every,
        timeout=args.timeout,
        deadline_s=args.deadline,
        device=args.device,
        greedy=args.greedy,
    )
    print("\n".join(report.lines()))
    if args.json:
        Path(args.json).write_text(json.dumps(asdict(report), indent=2) + "\n")
    ok = report.answered == report.sent and report.wrong_results == 0
    return 0 if ok else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
