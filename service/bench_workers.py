"""The processes of ``spherefast-service bench``: a Zenoh router, request clients and
stream cameras, each a ``multiprocessing`` (spawn) target.

Each reports ``("ready", name)`` on ``out`` once its routes are up (one answered request,
or one result back from the stream), waits for ``start``, runs, and reports
``("done", figures)``: a dict of plain numbers and lists.
"""

from __future__ import annotations

import collections
import json
import queue
import threading
import time
from typing import Any


def router(port: int, stop: Any, out: Any) -> None:
    """A router-mode Zenoh session on ``tcp/127.0.0.1:<port>`` until ``stop`` is set."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf):
        out.put(("ready", "router"))
        stop.wait()


def request_client(
    endpoint: str,
    camera: str,
    size_hw: tuple[int, int],
    fmt: str,
    duration_s: float,
    max_requests: int,
    start: Any,
    out: Any,
) -> None:
    """One request in flight, back to back, for ``duration_s`` (or ``max_requests``).

    Reports each round trip and the service's own timing of it (``KeypointsMessage.timing``:
    from the query's arrival to the reply, and the detect stage), so that a round trip
    splits into transport + client work and service time."""
    from .bench import noise_frame
    from .client import DetectorClient, ServiceError

    image = noise_frame(size_hw, 0)
    latencies: list[float] = []
    service: dict[str, list[float]] = {"total_s": [], "detect_s": [], "queue_s": []}
    errors: collections.Counter[str] = collections.Counter()
    with DetectorClient(endpoint, timeout=30) as c:
        for _ in range(5):  # routed, connected and warm before the clock starts
            c.detect(camera, image, format=fmt)
        out.put(("ready", camera))
        start.wait(600)
        t0 = time.perf_counter()
        end = t0 + duration_s
        while len(latencies) + sum(errors.values()) < max_requests:
            t = time.perf_counter()
            if t >= end:
                break
            try:
                kps = c.detect(camera, image, format=fmt)
                latencies.append(time.perf_counter() - t)
                for k, v in service.items():
                    v.append(kps.timing[k])
            except ServiceError as exc:  # counted: the target is "no error replies"
                errors[exc.code] += 1
        wall = time.perf_counter() - t0
    out.put(
        (
            "done",
            {"latencies_s": latencies, "service": service, "errors": dict(errors), "wall_s": wall},
        )
    )


def stream_camera(
    endpoint: str,
    camera: str,
    size_hw: tuple[int, int],
    fps: float,
    seconds: float,
    start: Any,
    out: Any,
) -> None:
    """Publish frames at ``fps`` on the camera's stream for ``seconds`` and count the
    keypoints that come back (by sequence number)."""
    from .bench import noise_frame
    from .client import DetectorClient

    image = noise_frame(size_hw, 1)
    arrived: dict[int, float] = {}
    back: queue.Queue[int] = queue.Queue()
    lock = threading.Lock()

    def on_result(kps: Any) -> None:
        with lock:
            arrived[kps.sequence] = time.perf_counter()
        back.put(kps.sequence)

    warm = 1 << 40  # warm-up frames' sequence numbers, never counted
    n = max(1, round(fps * seconds))
    with DetectorClient(endpoint, timeout=30) as c, c.subscribe(camera, on_result):
        while True:  # the subscription is routed asynchronously: until the first result
            c.publish(camera, image, sequence=warm)
            try:
                if back.get(timeout=0.5) >= warm:
                    break
            except queue.Empty:
                warm += 1
        out.put(("ready", camera))
        start.wait(600)
        sent: dict[int, float] = {}
        late = 0.0
        t0 = time.perf_counter()
        for i in range(n):
            due = t0 + i / fps
            now = time.perf_counter()
            if due > now:
                time.sleep(due - now)
            late = max(late, time.perf_counter() - due)
            sent[i] = time.perf_counter()
            c.publish(camera, image, sequence=i)
        deadline = time.perf_counter() + 2.0  # what is still on its way
        while time.perf_counter() < deadline:
            with lock:
                if all(i in arrived for i in sent):
                    break
            try:
                back.get(timeout=0.05)
            except queue.Empty:
                pass
    with lock:
        got = {i: arrived[i] - sent[i] for i in sent if i in arrived}
    out.put(
        (
            "done",
            {
                "camera": camera,
                "sent": n,
                "received": len(got),
                "latencies_s": list(got.values()),
                "publish_late_max_s": late,
            },
        )
    )
