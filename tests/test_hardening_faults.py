"""Faults: the service killed and restarted mid-run, clients vanishing mid-query, no GPU.

The service runs as ``spherefast-service serve`` in a subprocess where a fault needs a real
process (SIGKILL, exit status, output), in-process with an injected detector otherwise.
"""

from __future__ import annotations

import importlib.util
import queue
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from service_testing import (
    SIZE_HW,
    DetectionService,
    GatedFactory,
    client,
    endpoint,
    free_port,
    noise_image,
    service_config,
    wait_for,
    write_calibrations,
)

import spherefast_warp
from spherefast_service.client import ServiceError
from spherefast_service.codec.messages import decode_keypoints_proto
from spherefast_service.node import build_detector
from spherefast_warp import SphereFast
from spherefast_warp.camera import load as load_camera
from spherefast_warp.errors import DeviceError

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("load_test", REPO / "benchmarks" / "load_test.py")
load_test = importlib.util.module_from_spec(_spec)
sys.modules["load_test"] = load_test
_spec.loader.exec_module(load_test)

TIMEOUT = 1.5  # per request during the fault test: short, so the outage is seen quickly


@pytest.fixture(scope="module")
def calibs(tmp_path_factory):
    return write_calibrations(tmp_path_factory.mktemp("calib"))


@pytest.fixture(scope="module")
def reference(calibs):
    return SphereFast(load_camera(calibs["front"]), device="cpu")


def serve(calibs, port, *extra, log_level="ERROR"):
    args = load_test.serve_args(
        {"front": calibs["front"]}, port, "cpu", *extra, log_level=log_level
    )
    return load_test.ServiceProcess(args)


def recovered_sequences(path: Path) -> list[int]:
    """Keypoint sequences of an MCAP file read front to back (no footer needed)."""
    seqs = []
    with open(path, "rb") as fh:
        try:
            for _, channel, message in NonSeekingReader(fh).iter_messages(log_time_order=False):
                if channel.topic == "front/keypoints":
                    seqs.append(decode_keypoints_proto(message.data).sequence)
        except McapError:  # the record the kill cut short
            pass
    return seqs


def test_sigkill_and_restart_mid_run(calibs, reference, tmp_path):
    """Clients time out (never hang) while the service is down and recover when it is back;
    the killed run's recording is readable up to its last flush, the clean one complete."""
    port = free_port()
    record = tmp_path / "rec.mcap"
    images = [noise_image(SIZE_HW, s) for s in range(3)]
    want = [len(reference.detect(im)) for im in images]
    outcomes: queue.Queue = queue.Queue()
    stop = threading.Event()

    def steady_client() -> None:
        with client(port) as c:
            seq = 0
            while not stop.is_set():
                t0 = time.monotonic()
                try:
                    n = len(c.detect("front", images[seq % 3], sequence=seq, timeout=TIMEOUT))
                    outcomes.put(("ok", seq, time.monotonic() - t0, n == want[seq % 3]))
                except ServiceError as exc:  # typed outcome, kept for the assertions
                    outcomes.put((type(exc).__name__, seq, time.monotonic() - t0, None))
                seq += 1

    first = serve(calibs, port, "--record", str(record))
    second = None
    worker = threading.Thread(target=steady_client)
    try:
        first.wait_ready()
        worker.start()
        seen = [outcomes.get(timeout=30) for _ in range(10)]
        # The recorder flushes at least once a second while frames arrive: wait for data
        # on disk past the header, then keep answering a little longer.
        wait_for(lambda: record.stat().st_size > 1000, timeout=15, what="a flush")
        size_at_flush = record.stat().st_size
        while len(seen) < 20 or seen[-1][0] != "ok":
            seen.append(outcomes.get(timeout=30))
        first.proc.kill()  # SIGKILL: no clean-up of any kind
        assert first.proc.wait(10) == -signal.SIGKILL
        killed_at = len(seen)
        while sum(o[0] == "DetectTimeoutError" for o in seen[killed_at:]) < 2:
            seen.append(outcomes.get(timeout=30))
        second = serve(calibs, port, "--record", str(record))
        second.wait_ready()
        restarted_at = len(seen)
        while sum(o[0] == "ok" for o in seen[restarted_at:]) < 5:
            seen.append(outcomes.get(timeout=60))
        stop.set()
        worker.join(30)
        seen += [outcomes.get_nowait() for _ in range(outcomes.qsize())]
        assert second.stop(signal.SIGINT) == 0
    finally:
        stop.set()
        for proc in (first, second):
            if proc is not None and proc.proc.poll() is None:
                proc.proc.kill()
    assert not worker.is_alive()
    # Never a hang: every call ended within its timeout (plus scheduling slack), and
    # only with a result or a typed error.
    assert max(dt for _, _, dt, _ in seen) < TIMEOUT + 3.0
    assert {kind for kind, *_ in seen} <= {"ok", "DetectTimeoutError"}
    assert all(right for kind, _, _, right in seen if kind == "ok")
    down = [o for o in seen[killed_at:restarted_at] if o[0] == "DetectTimeoutError"]
    assert len(down) >= 2
    answered_after = [seq for kind, seq, *_ in seen[restarted_at:] if kind == "ok"]
    assert len(answered_after) >= 5

    # The killed run's file was kept (rec.1.mcap), not overwritten by the restart; read
    # front to back it gives the frames answered up to its last flush, in order.
    killed = tmp_path / "rec.1.mcap"
    assert killed.stat().st_size >= size_at_flush
    with open(killed, "rb") as fh, pytest.raises(McapError):
        make_reader(fh).get_summary()  # no footer: the seeking reader refuses it
    sent_first = [seq for _, seq, *_ in seen[: killed_at + 1]]
    got = recovered_sequences(killed)
    assert 1 <= len(got) and got == sent_first[: len(got)]
    print(
        f"killed run: {len(got)} of {killed_at} answered frames recovered; outage: "
        f"{len(down)} timeouts; after restart: {len(answered_after)} answered"
    )
    # The cleanly stopped run's file is complete: summary, every frame it answered.
    with open(record, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        clean = [
            decode_keypoints_proto(m.data).sequence
            for _, ch, m in reader.iter_messages(topics=["front/keypoints"])
        ]
    assert summary is not None
    assert set(answered_after) <= set(clean) <= {seq for _, seq, *_ in seen}
    assert summary.statistics.message_count == 2 * len(clean)


CHILD = textwrap.dedent(
    """
    import sys, time, zenoh, json
    from spherefast_service.codec import RAW_ENCODING, encode_raw_frame
    import numpy as np
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    s = zenoh.open(conf)
    frame = encode_raw_frame(np.zeros((240, 320), np.uint8))
    pending = [s.get("spherefast/v1/front/detect", payload=frame, encoding=RAW_ENCODING, timeout=600) for _ in range(4)]
    print("sent", flush=True)
    time.sleep(600)
    """
)


def test_client_vanishing_mid_query_releases_its_work(calibs, reference):
    port = free_port()
    factory = GatedFactory()
    with DetectionService(service_config(calibs, port), detector_factory=factory) as svc:
        det, pipe = factory.detectors["front"], svc.pipelines["front"]
        det.gate.clear()
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD, endpoint(port)], stdout=subprocess.PIPE, text=True
        )
        try:
            assert child.stdout.readline().strip() == "sent"
            det.entered.get(timeout=20)  # the first of its 4 queries holds the detector
            wait_for(lambda: pipe.stats().get("requests") == 4, what="the 4 queries")
            child.kill()  # the querier disappears with 4 queries in flight
            child.wait(10)
        finally:
            if child.poll() is None:
                child.kill()
            det.gate.set()
        wait_for(lambda: pipe.stats()["requests_in_flight"] == 0, what="the slots to be freed")
        stats = pipe.stats()
        assert stats["processed"] + sum(v for k, v in stats.items() if k.startswith("err")) == 4
        img = noise_image(SIZE_HW, 8)
        with client(port) as c:
            got = c.detect("front", img, timeout=20)
        assert len(got) == len(reference.detect(img)) > 0


def test_missing_gpu_without_fallback_exits_with_a_clear_message(calibs):
    if spherefast_warp.device.resolve_device(None) != "cpu":
        pytest.skip("a CUDA device is present: the missing-GPU path cannot happen here")
    proc = serve(calibs, free_port(), "--device", "cuda:0")
    assert proc.proc.wait(60) == 1
    while proc.lines.get(timeout=10) is not None:  # the rest of its output
        pass
    text = "".join(proc.output)
    assert "cannot start on the requested device" in text
    assert "no CUDA device is available (use --device cpu, or allow --cpu-fallback)" in text


def test_missing_gpu_falls_back_to_cpu_when_allowed(calibs, reference):
    if spherefast_warp.device.resolve_device(None) != "cpu":
        pytest.skip("a CUDA device is present: the missing-GPU path cannot happen here")
    port = free_port()
    with serve(calibs, port, "--device", "cuda:0", "--cpu-fallback", log_level="WARNING") as p:
        p.wait_ready()
        with client(port) as c:
            assert c.info("front")["detector"]["device"] == "cpu"
            img = noise_image(SIZE_HW, 2)
            assert len(c.detect("front", img, timeout=20)) == len(reference.detect(img))
    assert "falling back to the CPU" in "".join(p.output)


class FailingGpuDetector(SphereFast):
    """Builds on the CPU, but pretends a non-CPU device fails on its first launch."""

    def __init__(self, model, config=None, *, device=None, **kwargs):
        self.broken = device != "cpu"
        super().__init__(model, config, device="cpu", **kwargs)

    def detect(self, image, **kwargs):
        if self.broken:
            raise RuntimeError("CUDA error 700: an illegal memory access was encountered")
        return super().detect(image, **kwargs)


@pytest.mark.parametrize("fallback", [False, True])
def test_gpu_failing_at_start(calibs, reference, monkeypatch, fallback):
    monkeypatch.setattr(spherefast_warp, "SphereFast", FailingGpuDetector)
    port = free_port()
    cfg = service_config(calibs, port, device="cuda:0", cpu_fallback=fallback)
    if not fallback:
        with pytest.raises(DeviceError, match="failed its first detection: CUDA error 700"):
            DetectionService(cfg, detector_factory=build_detector).start()
        return
    with DetectionService(cfg, detector_factory=build_detector) as svc, client(port) as c:
        assert not svc.pipelines["front"].detector.broken
        img = noise_image(SIZE_HW, 3)
        assert len(c.detect("front", img, timeout=20)) == len(reference.detect(img))
