"""The per-camera pipeline on its own (a fake detector and sink, no Zenoh): stages,
shutdown, the fair share per client and the frame memory it hands the detector."""

from __future__ import annotations

import queue
import threading
from types import SimpleNamespace

import numpy as np

from spherefast_service.codec import ErrorCode, encode_raw_frame
from spherefast_service.pipeline import CameraPipeline, Job
from spherefast_service.request_queue import FairRequestQueue

SIZE_HW = (8, 10)


class FakeDetector:
    """Returns one keypoint at (sequence-dependent) pixel; waits on ``gate``."""

    def __init__(self) -> None:
        self.model = SimpleNamespace(size_hw=SIZE_HW)
        self.settings = {"threshold": 20, "n": 9}
        self.gate = threading.Event()
        self.gate.set()
        self.entered: queue.Queue = queue.Queue()

    def detect(self, image, threshold=None, n=None):
        self.entered.put(1)
        self.gate.wait(10)
        value = float(image[0, 0])
        return SimpleNamespace(
            xy=np.array([[value, 0.0]], np.float32),
            bearings=np.array([[0.0, 0.0, 1.0]], np.float32),
            scores=np.array([threshold or 20], np.float32),
            truncated=False,
            image_size_hw=SIZE_HW,
        )


class QueueSink:
    def __init__(self) -> None:
        self.out: queue.Queue = queue.Queue()

    def deliver(self, camera, job, msg):
        self.out.put(("ok", job.token, msg))

    def fail(self, camera, job, code, message):
        self.out.put(("err", job.token, code))


def frame(value: int) -> bytes:
    return encode_raw_frame(np.full(SIZE_HW, value, np.uint8))


def test_close_answers_everything_queued_then_refuses():
    det, sink = FakeDetector(), QueueSink()
    pipe = CameraPipeline("cam", det, sink, request_queue=8)
    det.gate.clear()
    for i in range(5):
        assert pipe.submit_request(Job("request", frame(i), sequence=i, token=i)) is None
    det.entered.get(timeout=10)
    closer = threading.Thread(target=pipe.close)
    closer.start()
    det.gate.set()
    closer.join(10)
    results = [sink.out.get(timeout=5) for _ in range(5)]
    assert [(kind, tok, k.sequence) for kind, tok, k in results] == [("ok", i, i) for i in range(5)]
    assert (
        pipe.submit_request(Job("request", frame(0), sequence=0, token=9))
        is ErrorCode.SHUTTING_DOWN
    )
    assert pipe.stats()["processed"] == 5 and pipe.stats()["requests_in_flight"] == 0


def test_overrides_and_errors_release_their_slot():
    det, sink = FakeDetector(), QueueSink()
    pipe = CameraPipeline("cam", det, sink, request_queue=1)
    try:
        pipe.submit_request(
            Job("request", frame(7), sequence=1, token="a", params={"threshold": "33"})
        )
        kind, _, kps = sink.out.get(timeout=10)
        assert (kind, kps.settings["threshold"], float(kps.scores[0])) == ("ok", 33, 33.0)
        pipe.submit_request(Job("request", b"junk", token="b"))
        assert sink.out.get(timeout=10) == ("err", "b", ErrorCode.BAD_FRAME)
        big = encode_raw_frame(np.zeros((9, 10), np.uint8))
        pipe.submit_request(Job("request", big, token="c"))
        assert sink.out.get(timeout=10) == ("err", "c", ErrorCode.SIZE_MISMATCH)
        assert (
            pipe.submit_request(Job("request", frame(1), sequence=2, token="d")) is None
        )  # slot free
        assert sink.out.get(timeout=10)[0] == "ok"
        stats = pipe.stats()
        assert (stats["errors.bad_frame"], stats["errors.size_mismatch"]) == (1, 1)
    finally:
        pipe.close()


def test_requests_and_stream_alternate_when_both_wait():
    det, sink = FakeDetector(), QueueSink()
    pipe = CameraPipeline("cam", det, sink, stream_queue=4, request_queue=8)
    det.gate.clear()
    pipe.submit_request(Job("request", frame(0), sequence=0, token="r0"))
    det.entered.get(timeout=10)  # r0 holds the detector
    for i in (1, 2, 3):
        pipe.submit_request(Job("request", frame(0), sequence=i, token=f"r{i}"))
        pipe.submit_stream(Job("stream", frame(0), sequence=10 + i, token=f"s{i}"))
    det.gate.set()
    order = [sink.out.get(timeout=10)[1] for _ in range(7)]
    pipe.close()
    # After r0: the hand-over already holds r1; then the paths take turns.
    assert order[0] == "r0" and sorted(order) == sorted(["r0", "r1", "r2", "r3", "s1", "s2", "s3"])
    assert order.index("s1") < order.index("r3")


# Fair share ---------------------------------------------------------------------------


def test_clients_are_served_round_robin():
    q = FairRequestQueue(capacity=16)
    for client, item in [("g", 1), ("g", 2), ("g", 3), ("a", 4), ("b", 5), ("a", 6)]:
        assert q.admit(client, item)
    assert [q.pop() for _ in range(6)] == [
        ("g", 1),
        ("a", 4),
        ("b", 5),
        ("g", 2),
        ("a", 6),
        ("g", 3),
    ]
    assert (len(q), q.in_flight, q.clients) == (0, 6, 3)  # popped is still in flight
    for client in "gggaab":
        q.release(client)
    assert (q.in_flight, q.clients) == (0, 0)


def test_a_greedy_client_gives_its_newest_slot_to_a_polite_one():
    det, sink = FakeDetector(), QueueSink()
    pipe = CameraPipeline("cam", det, sink, request_queue=4)
    det.gate.clear()
    try:
        greedy = [Job("request", frame(i), sequence=i, token=f"g{i}", client="g") for i in range(5)]
        assert pipe.submit_request(greedy[0]) is None
        det.entered.get(timeout=10)  # g0 holds the detector
        assert [pipe.submit_request(j) for j in greedy[1:4]] == [None] * 3  # the queue is full
        assert pipe.submit_request(greedy[4]) is ErrorCode.BUSY  # alone: nothing to take
        polite = Job("request", frame(9), sequence=9, token="p", client="p")
        assert pipe.submit_request(polite) is None  # takes g3's slot: g3 is answered busy
        assert sink.out.get(timeout=10) == ("err", "g3", ErrorCode.BUSY)
        second = Job("request", frame(8), sequence=8, token="p2", client="p")
        assert pipe.submit_request(second) is None  # g holds 3, p 1: one more moves over
        assert sink.out.get(timeout=10) == ("err", "g2", ErrorCode.BUSY)
        third = Job("request", frame(7), sequence=7, token="p3", client="p")
        assert pipe.submit_request(third) is ErrorCode.BUSY  # 2 and 2: a fair share each
        det.gate.set()
        done = {sink.out.get(timeout=10)[1] for _ in range(4)}
        assert done == {"g0", "g1", "p", "p2"}
        stats = pipe.stats()
        assert (stats["busy"], stats["busy.evicted"], stats["requests_in_flight"]) == (4, 2, 0)
    finally:
        det.gate.set()
        pipe.close()


# Frame memory -------------------------------------------------------------------------


class TransportPayload:
    """Stands for Zenoh's ZBytes: ``to_bytes()`` is the one copy, into immutable bytes."""

    def __init__(self, data: bytes) -> None:
        self.data = bytes(data)

    def to_bytes(self) -> bytes:
        return self.data


class KeepingSink(QueueSink):
    """Keeps each delivered job's frame, as the recorder does after the reply."""

    def deliver(self, camera, job, msg):
        self.out.put(("ok", job.token, job.frame))


def test_the_detector_sees_a_view_of_the_payload_bytes():
    seen: queue.Queue = queue.Queue()

    class Viewing(FakeDetector):
        def detect(self, image, threshold=None, n=None):
            seen.put(image)
            return super().detect(image, threshold, n)

    det, sink = Viewing(), QueueSink()
    pipe = CameraPipeline("cam", det, sink)
    payload = TransportPayload(frame(5))
    try:
        pipe.submit_request(Job("request", payload, token="t"))
        assert sink.out.get(timeout=10)[0] == "ok"
    finally:
        pipe.close()
    image = seen.get(timeout=1)
    assert np.shares_memory(image, np.frombuffer(payload.data, np.uint8))  # zero copies
    assert not image.flags.writeable


def test_a_frame_kept_after_the_reply_never_aliases_a_reused_buffer():
    det, sink = FakeDetector(), KeepingSink()
    pipe = CameraPipeline("cam", det, sink)
    buffer = bytearray(frame(5))  # a buffer its owner reuses once the job is answered
    try:
        pipe.submit_request(Job("request", buffer, token="t"))
        kind, _, kept = sink.out.get(timeout=10)
    finally:
        pipe.close()
    buffer[:] = bytes(len(buffer))
    assert kind == "ok" and int(kept.image[0, 0]) == 5 and kept.image.shape == SIZE_HW
    assert bytes(kept.message)[-5:] == bytes([5] * 5)
