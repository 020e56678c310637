"""The service's batching: several waiting requests of a camera go to one detect_batch.

Results must be what unbatched detection gives, to each request its own (or its own
error); a request that waits alone is detected at once (the detect stage never waits to
fill a batch: checked on the structure of its waits, not on a clock).
"""

from __future__ import annotations

import queue
import threading
from typing import Any

import numpy as np
import pytest
from conftest import smooth_noise
from service_testing import wait_for

from spherefast_service import pipeline as pipeline_module
from spherefast_service.codec import ErrorCode, encode_raw_frame
from spherefast_service.pipeline import CameraPipeline, Job
from spherefast_warp import EquidistantModel, SphereFast
from spherefast_warp.errors import ImageShapeError

LENS = EquidistantModel.from_fov(190.0, size_hw=(64, 80), margin_px=2.0)


class Gated:
    """A detector (real or fake) behind a gate; records each call's number of frames."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.model, self.settings = inner, inner.model, inner.settings
        self.config = getattr(inner, "config", None)
        self.gate, self.entered = threading.Event(), queue.Queue()
        self.gate.set()
        self.calls: list[tuple[str, int]] = []

    def _enter(self, name: str, frames: int) -> None:
        self.calls.append((name, frames))
        self.entered.put(name)
        assert self.gate.wait(30), "test gate never opened"

    def detect(self, image: np.ndarray, **kw: Any) -> Any:
        self._enter("detect", 1)
        return self.inner.detect(image, **kw)

    def detect_batch(self, frames: list[np.ndarray], **kw: Any) -> list[Any]:
        self._enter("detect_batch", len(frames))
        return self.inner.detect_batch(frames, **kw)


class QueueSink:
    def __init__(self) -> None:
        self.out: queue.Queue = queue.Queue()

    def deliver(self, camera, job, msg):
        self.out.put((job.token, "ok", msg))

    def fail(self, camera, job, code, message):
        self.out.put((job.token, "err", code))


def run(pipe: CameraPipeline, det: Gated, jobs: list[Job]) -> dict[Any, list]:
    """Hold the detector on the first job, queue the others, release: {token: result},
    in the order the results came."""
    sink: QueueSink = pipe.sink  # type: ignore[assignment]
    det.gate.clear()
    assert pipe.submit_request(jobs[0]) is None
    det.entered.get(timeout=30)
    for job in jobs[1:]:
        assert pipe.submit_request(job) is None
    wait_for(lambda: pipe.stats()["ready"] == min(len(jobs) - 1, pipe.batch_max), what="ready")
    det.gate.set()
    results = [sink.out.get(timeout=60) for _ in jobs]
    return {token: rest for token, *rest in results}


def frame(image: np.ndarray) -> bytes:
    return encode_raw_frame(image, frame_id="lens")


@pytest.fixture(scope="module")
def detector():
    return SphereFast(LENS, ring="constant", device="cpu")


def test_batched_results_are_the_unbatched_ones(detector):
    images = [smooth_noise(LENS.size_hw, s) for s in range(8)]
    got = {}
    for batch_max in (1, 8):
        det = Gated(detector)
        pipe = CameraPipeline("lens", det, QueueSink(), request_queue=16, batch_max=batch_max)
        try:
            jobs = [
                Job("request", frame(im), sequence=i, token=i, params={"threshold": "25"})
                for i, im in enumerate(images)
            ]
            got[batch_max] = run(pipe, det, jobs)
            stats = pipe.stats()
        finally:
            pipe.close()
        assert [n for _, n in det.calls] == ([1] * 8 if batch_max == 1 else [1, 7])
        assert stats.get("batched_frames", 0) == (7 if batch_max == 8 else 0)
    for i, im in enumerate(images):
        (kind1, one), (kind8, many) = got[1][i], got[8][i]
        want = detector.detect(im, threshold=25)
        assert kind1 == kind8 == "ok" and len(many) == len(want) > 0
        for a, b in ((one, many), (many, want)):
            np.testing.assert_array_equal(a.xy, b.xy)
            np.testing.assert_array_equal(a.bearings, b.bearings)
            np.testing.assert_array_equal(a.scores, b.scores)
        assert (many.sequence, many.frame_id, many.settings) == (i, "lens", one.settings)
        assert many.settings["threshold"] == 25


class Picky:
    """A fake detector: a frame whose first pixel is 13 is bad (for detect and the batch)."""

    model = LENS
    settings = {"threshold": 20}

    def _one(self, image: np.ndarray, threshold: int = 20) -> Any:
        if image[0, 0] == 13:
            raise ImageShapeError("pixel 13 is unlucky")
        return detector_result(float(image[0, 0]), threshold)

    def detect(self, image: np.ndarray, threshold: int = 20) -> Any:
        return self._one(image, threshold)

    def detect_batch(self, frames: list[np.ndarray], threshold: int = 20) -> list[Any]:
        return [self._one(f, threshold) for f in frames]  # one bad frame fails the call


def detector_result(value: float, threshold: int) -> Any:
    from types import SimpleNamespace

    return SimpleNamespace(
        xy=np.array([[value, 0.0]], np.float32),
        bearings=np.array([[0.0, 0.0, 1.0]], np.float32),
        scores=np.array([threshold], np.float32),
        truncated=False,
        image_size_hw=LENS.size_hw,
    )


def test_order_overrides_and_errors_stay_per_request():
    det = Gated(Picky())
    sink = QueueSink()
    pipe = CameraPipeline("lens", det, sink, request_queue=16)
    values = [1, 2, 13, 4, 5, 6]
    params = [{}, {"threshold": "30"}, {}, {}, {"threshold": "30"}, {}]
    jobs = [
        Job("request", frame(np.full(LENS.size_hw, v, np.uint8)), sequence=i, token=i, params=p)
        for i, (v, p) in enumerate(zip(values, params))
    ]
    try:
        got = run(pipe, det, jobs)
    finally:
        pipe.close()
    assert got[2] == ["err", ErrorCode.BAD_FRAME]  # the bad frame alone fails
    for i in (0, 1, 3, 4, 5):
        kind, kps = got[i]
        assert kind == "ok" and (float(kps.xy[0, 0]), kps.sequence) == (values[i], i)
        assert float(kps.scores[0]) == (30.0 if params[i] else 20.0)
    # After the held job 0: a batch per set of overrides, the oldest job's first ([1, 4]
    # at threshold 30, then [2, 3, 5]); the one with the bad frame is retried frame by
    # frame. Results come in that order (an error is answered at once, by the detect stage).
    batches = [("detect", 1), ("detect_batch", 2), ("detect_batch", 3)]
    assert det.calls == batches + [("detect", 1)] * 3
    assert [token for token, (kind, _) in got.items() if kind == "ok"] == [0, 1, 4, 3, 5]


class RecordingCondition(threading.Condition):
    """Records every wait: (thread name, timeout, frames ready at the time)."""

    waits: list[tuple[str, Any, int]] = []
    ready = staticmethod(lambda: 0)

    def wait(self, timeout: float | None = None) -> bool:
        RecordingCondition.waits.append(
            (threading.current_thread().name, timeout, RecordingCondition.ready())
        )
        return super().wait(timeout)


def test_a_lone_request_is_detected_without_waiting_for_a_batch(monkeypatch):
    monkeypatch.setattr(pipeline_module.threading, "Condition", RecordingCondition)
    RecordingCondition.waits = []
    det = Gated(Picky())
    sink = QueueSink()
    pipe = CameraPipeline("lens", det, sink, request_queue=16, batch_max=8)
    RecordingCondition.ready = staticmethod(lambda: len(pipe._ready))
    try:
        for i in range(3):  # one at a time: each waits alone
            assert (
                pipe.submit_request(
                    Job("request", frame(np.full(LENS.size_hw, 1, np.uint8)), sequence=i, token=i)
                )
                is None
            )
            assert sink.out.get(timeout=30)[:2] == (i, "ok")
    finally:
        pipe.close()
    assert det.calls == [("detect", 1)] * 3
    # The detect stage waits between the requests, but only while no frame is ready and
    # never with a timeout (as a wait to fill a batch would).
    detect_waits = [w for w in RecordingCondition.waits if w[0].endswith("detect_loop")]
    assert len(detect_waits) >= 3
    assert all(timeout is None and ready == 0 for _, timeout, ready in detect_waits)
