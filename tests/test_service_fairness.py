"""A fair share per client over real Zenoh sessions on loopback (issue 17, item 13).

Before: one greedy client keeping 16 queries in flight filled the camera's request queue,
and the others got ``busy`` (41 of 45). Now each client has a FIFO of its own, served
round-robin, and a polite client takes a slot from a heavier one when the queue is full.
Clients name themselves with Zenoh's source info on the query (their session's id).
"""

from __future__ import annotations

import collections
import json
import queue
import threading

import pytest
import zenoh
from service_testing import (
    SIZE_HW,
    DetectionService,
    assert_same_keypoints,
    endpoint,
    free_port,
    noise_image,
    router_session,
    service_config,
    write_calibrations,
)

from spherefast_service.client import BadRequestError, DetectorClient
from spherefast_service.codec import (
    RAW_ENCODING,
    ErrorCode,
    decode_error,
    decode_keypoints,
    encode_error,
    encode_raw_frame,
)
from spherefast_service.keys import key
from spherefast_warp import SphereFast
from spherefast_warp.camera import load as load_camera


def peer(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint(port)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


class Client:
    """A raw Zenoh querier that says who it is (source info: its session's id)."""

    def __init__(self, port: int) -> None:
        self.session = peer(port)
        self.identity = self.session.declare_querier(key("front", "detect"))
        self._sn = iter(range(1 << 31))
        self._lock = threading.Lock()

    def ask(self, payload: bytes) -> tuple[str, object]:
        with self._lock:
            source = zenoh.SourceInfo(self.identity.id, next(self._sn))
        replies = list(
            self.session.get(
                key("front", "detect"),
                payload=payload,
                encoding=RAW_ENCODING,
                timeout=30,
                source_info=source,
            )
        )
        if not replies:
            return "silence", None
        if replies[0].ok is not None:
            ok = replies[0].ok
            return "ok", decode_keypoints(ok.payload.to_bytes(), str(ok.encoding))
        return decode_error(replies[0].err.payload.to_bytes())

    def close(self) -> None:
        self.session.close()


@pytest.fixture(scope="module")
def calibs(tmp_path_factory):
    return write_calibrations(tmp_path_factory.mktemp("calib"))


def test_a_greedy_client_does_not_starve_the_polite_ones(calibs):
    port = free_port()
    cfg = service_config({"front": calibs["front"]}, port, request_queue=16)
    image = noise_image(SIZE_HW, 3)
    payload = encode_raw_frame(image)
    want = SphereFast(load_camera(calibs["front"]), device="cpu").detect(image)
    greedy_outcomes: collections.Counter[str] = collections.Counter()
    polite_outcomes: list[str] = []
    stop = threading.Event()
    with DetectionService(cfg) as svc:
        greedy, polite = Client(port), [Client(port) for _ in range(3)]
        try:
            assert greedy.ask(payload)[0] == "ok"  # routes are up
            counts_lock = threading.Lock()

            def flood() -> None:  # one of 16 threads: 16 queries in flight, resent at once
                while not stop.is_set():
                    kind, _ = greedy.ask(payload)
                    with counts_lock:
                        greedy_outcomes[kind] += 1
                    if kind == "busy":
                        stop.wait(0.005)  # a busy client backs off briefly, as the docs ask

            flooders = [threading.Thread(target=flood) for _ in range(16)]
            for t in flooders:
                t.start()

            def behave(c: Client) -> None:  # one query at a time
                for _ in range(6):
                    kind, kps = c.ask(payload)
                    polite_outcomes.append(kind)
                    if kind == "ok":
                        assert_same_keypoints(kps, want)

            try:
                politeness = [threading.Thread(target=behave, args=(c,)) for c in polite]
                for t in politeness:
                    t.start()
                for t in politeness:
                    t.join(120)
            finally:
                stop.set()
                for t in flooders:
                    t.join(60)
        finally:
            for c in (greedy, *polite):
                c.close()
    assert polite_outcomes == ["ok"] * 18, collections.Counter(polite_outcomes)
    assert greedy_outcomes["ok"] > 0 and greedy_outcomes["silence"] == 0, greedy_outcomes
    assert set(greedy_outcomes) <= {"ok", "busy"}, greedy_outcomes
    stats = svc.pipelines["front"].stats()  # final once the service closed
    assert stats["processed"] == 1 + 18 + greedy_outcomes["ok"]
    assert stats["busy"] == greedy_outcomes["busy"] and stats["requests_in_flight"] == 0


def test_the_client_names_its_session_in_every_request():
    """DetectorClient sets the query's source info to its session: each client its share."""
    port = free_port()
    seen: queue.Queue = queue.Queue()

    def answer(query: zenoh.Query) -> None:  # a stand-in service: records, refuses
        info = query.source_info
        seen.put(None if info is None else str(info.source_id.zid))
        query.reply_err(encode_error(ErrorCode.BAD_REQUEST, "probe"))
        query.drop()

    with router_session(port) as server:
        queryable = server.declare_queryable(key("probe", "detect"), answer, complete=True)
        clients = [DetectorClient(endpoint(port), timeout=10) for _ in range(2)]
        try:
            for c in clients:
                for _ in range(2):
                    with pytest.raises(BadRequestError, match="probe"):
                        c.detect("probe", noise_image(SIZE_HW, 0))
            ids = [seen.get(timeout=5) for _ in range(4)]
            sessions = [str(c._session.zid()) for c in clients]
        finally:
            for c in clients:
                c.close()
            queryable.undeclare()
    assert (
        ids == [sessions[0], sessions[0], sessions[1], sessions[1]] and sessions[0] != sessions[1]
    )
