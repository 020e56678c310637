"""Replicas of one camera on loopback, behind a router: load sharing, SIGKILL of a
replica mid-load, the stream processed once.

The replica logic itself (``spherefast_service.replicas``) is tested without a network
in ``test_replicas.py``; the same set-up across simulated hosts and a lossy WAN is in
``test_netsim.py``. Timings are printed (``-s``), never asserted.
"""

from __future__ import annotations

import collections
import queue
import signal
import threading
import time

import pytest
from service_testing import (
    SIZE_HW,
    DetectionService,
    GatedFactory,
    ServiceProcess,
    assert_same_keypoints,
    endpoint,
    noise_image,
    wait_for,
    write_calibrations,
)

from spherefast_service.client import DetectorClient, ServiceError
from spherefast_service.config import load_config
from spherefast_warp import SphereFast
from spherefast_warp.camera import load as load_camera

FRAMES = 4


@pytest.fixture(scope="module")
def calibs(tmp_path_factory):
    return write_calibrations(tmp_path_factory.mktemp("calib"))


def replica_process(calibs, port: int, name: str) -> ServiceProcess:
    return ServiceProcess(
        ["--log-level", "WARNING", "serve", "--mode", "client", "--connect", endpoint(port),
         "--multicast-scouting", "off", "--device", "cpu", "--no-auto-mask",
         "--instance", name, "--camera", f"front={calibs['front']}"]
    )  # fmt: skip


def processed(c: DetectorClient, instance: str) -> int:
    return int(c.info("front", instance=instance, timeout=10)["stats"].get("processed", 0))


def run_clients(clients, frames, per_client: int, on_answer=None) -> list[tuple]:
    """Each client sends ``per_client`` requests, one at a time; ``(client, frame,
    start, end, result or exception)`` per request."""
    out: list[tuple] = []
    lock = threading.Lock()

    def run(k: int, c: DetectorClient) -> None:
        for i in range(per_client):
            f = (k + i) % len(frames)
            t0 = time.monotonic()
            try:
                got: object = c.detect("front", frames[f])
            except ServiceError as exc:
                got = exc
            with lock:
                out.append((k, f, t0, time.monotonic(), got))
                if on_answer is not None:
                    on_answer(len(out))

    threads = [threading.Thread(target=run, args=(k, c)) for k, c in enumerate(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    return out


def test_two_replicas_share_the_load_and_a_sigkill_loses_no_request(calibs, router):
    ref = SphereFast(load_camera(calibs["front"]), device="cpu")
    frames = [noise_image(SIZE_HW, 40 + k) for k in range(FRAMES)]
    want = [ref.detect(f) for f in frames]
    with (
        replica_process(calibs, router, "gpu0") as a,
        replica_process(calibs, router, "gpu1") as b,
    ):
        a.wait_ready()
        b.wait_ready()
        clients = [DetectorClient(endpoint(router), mode="client", timeout=10.0) for _ in range(8)]
        try:
            wait_for(
                lambda: all(c.replicas("front") == ("gpu0", "gpu1") for c in clients),
                what="every client to see both replicas",
            )
            before = {i: processed(clients[0], i) for i in ("gpu0", "gpu1")}
            shared = run_clients(clients, frames, per_client=10)
            after = {i: processed(clients[0], i) for i in ("gpu0", "gpu1")}
            served = {i: after[i] - before[i] for i in after}
            # each request to one replica (and to a second only if the first took longer
            # than its share of the timeout: done twice, answered once)
            again = sum(c._dispatcher.counts[i]["timeout"] for c in clients for i in served)
            assert 80 <= sum(served.values()) <= 80 + again, (served, again)
            assert 0.4 <= served["gpu0"] / sum(served.values()) <= 0.6, served
            for _, f, _, _, got in shared:
                assert not isinstance(got, Exception), got
                assert_same_keypoints(got, want[f])

            killed_at: list[float] = []

            def kill_after_40(n: int) -> None:
                if n == 40 and not killed_at:
                    a.proc.send_signal(signal.SIGKILL)
                    killed_at.append(time.monotonic())

            loaded = run_clients(clients, frames, per_client=15, on_answer=kill_after_40)
        finally:
            for c in clients:
                c.close()
    assert killed_at, "the kill did not happen"
    failures = [got for *_, got in loaded if isinstance(got, Exception)]
    assert len(loaded) == 120 and failures == []  # no request lost, none an error
    for _, f, _, _, got in loaded:
        assert_same_keypoints(got, want[f])
    kill = killed_at[0]
    in_flight = [end - kill for _, _, start, end, _ in loaded if start <= kill <= end]
    print(
        f"\nshare before the kill {served}; {len(in_flight)} requests in flight at the kill, "
        f"answered {max(in_flight, default=0):.3f} s after it at most"
    )


def in_process_replica(calibs, port: int, name: str, factory=None) -> DetectionService:
    cfg = load_config(
        cameras=[("front", str(calibs["front"]))],
        overrides={
            "zenoh.mode": "client",
            "zenoh.listen": [],
            "zenoh.connect": [endpoint(port)],
            "zenoh.multicast_scouting": False,
            "device": "cpu",
            "instance": name,
            "detector.auto_mask": False,
            "stream_queue": 64,  # this test counts partitioning, not drops
        },
    )
    return DetectionService(cfg, detector_factory=factory)


def test_each_stream_frame_is_processed_by_one_replica(calibs, router):
    image = noise_image(SIZE_HW, 9)
    got: queue.Queue[int] = queue.Queue()
    with (
        in_process_replica(calibs, router, "gpu0") as a,
        in_process_replica(calibs, router, "gpu1") as b,
        DetectorClient(endpoint(router), mode="client") as c,
        c.subscribe("front", lambda kps: got.put(int(kps.sequence))),
    ):
        wait_for(lambda: c.replicas("front") == ("gpu0", "gpu1"), what="both replicas")
        wait_for(
            lambda: all(s._replicas.live("front") == ("gpu0", "gpu1") for s in (a, b)),
            what="each replica to see the other",
        )
        c.detect("front", image, timeout=10)  # the path is up end to end
        for seq in range(40):
            c.publish("front", image, sequence=seq)
            time.sleep(0.02)
        stats: dict[str, dict] = {}

        def seen_by_both() -> bool:
            for s in (a, b):
                stats[s.instance] = s.camera_info("front")["stats"]
            return all(
                st.get("stream_frames", 0) + st.get("stream_other_replica", 0) == 40
                for st in stats.values()
            )

        wait_for(seen_by_both, timeout=30, what="both replicas to see the 40 frames")
        mine = [stats[i].get("stream_frames", 0) for i in ("gpu0", "gpu1")]
        dropped = sum(st.get("stream_dropped", 0) for st in stats.values())
        wait_for(lambda: got.qsize() >= 40 - dropped, timeout=30, what="the results")
    seen: collections.Counter[int] = collections.Counter()
    while not got.empty():
        seen[got.get()] += 1
    assert mine == [20, 20]  # each frame entered one replica: sequences alternate over the two
    assert all(n == 1 for n in seen.values()), seen  # never twice
    assert len(seen) == 40 - dropped
    print(f"\nstream: {len(seen)} of 40 frames answered once, {dropped} dropped; {stats}")


def test_a_hung_replica_gets_its_share_of_the_timeout_then_another_answers_once(calibs, router):
    """gpu0 hangs in its detector: a request sent to it moves to gpu1 after half the
    timeout, answered once; gpu0 is avoided afterwards; its late answer is never read."""
    image = noise_image(SIZE_HW, 11)
    want = SphereFast(load_camera(calibs["front"]), device="cpu").detect(image)
    gated = GatedFactory()
    with (
        in_process_replica(calibs, router, "gpu0", factory=gated) as a,
        in_process_replica(calibs, router, "gpu1"),
        DetectorClient(endpoint(router), mode="client") as c,
    ):
        wait_for(lambda: c.replicas("front") == ("gpu0", "gpu1"), what="both replicas")
        gate = gated.detectors["front"].gate
        gate.clear()
        try:
            answers = [c.detect("front", image, timeout=4.0) for _ in range(3)]
        finally:
            gate.set()
        for got in answers:
            assert_same_keypoints(got, want)
        counts = c._dispatcher.counts
        # asked once (first or second request, as the round robin falls), timed out (after
        # 2 s, half of 4, or 4 of gpu1's answer times if gpu1 answered first), then
        # suspect: the other requests went straight to gpu1
        assert counts["gpu0"]["sent"] == 1 and counts["gpu0"]["timeout"] == 1, counts
        assert counts["gpu1"]["answered"] == 3 and "answered" not in counts["gpu0"], counts
        # gpu0 did detect the frame once its detector was released: work done twice,
        # answered once (its reply went to an attempt nobody reads any more)
        wait_for(lambda: a.pipelines["front"].stats().get("processed", 0) >= 1, what="gpu0")
