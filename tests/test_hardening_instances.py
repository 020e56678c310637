"""Several instances on one Zenoh network: who serves which camera (liveliness), what a
client sees when an instance goes away, replicas and clashing settings.

Issue 17 items 9 and 10. Before: with two instances serving different cameras, stopping
one made every detect for its camera fail at once with UnknownCameraError (from the
other's catch-all); two instances serving one camera id with different settings both
answered, silently and differently.
"""

from __future__ import annotations

import json
import queue
import threading

import pytest
from service_testing import (
    DEMO_CAMERAS_HW,
    SIZE_HW,
    DetectionService,
    assert_same_keypoints,
    endpoint,
    noise_image,
    wait_for,
    write_calibrations,
)

from spherefast_service.client import (
    DetectorClient,
    DetectTimeoutError,
    ServiceError,
    UnknownCameraError,
)
from spherefast_service.codec import RAW_ENCODING, decode_error, encode_raw_frame
from spherefast_service.config import load_config
from spherefast_service.keys import instance_key, key
from spherefast_service.node import CameraClashError
from spherefast_warp import SphereFast
from spherefast_warp.camera import load as load_camera

REAR_HW = DEMO_CAMERAS_HW["rear"]


@pytest.fixture(scope="module")
def calibs(tmp_path_factory):
    return write_calibrations(tmp_path_factory.mktemp("calib"))


def instance(calibs, router_port: int, name: str, *cams: str, **overrides):
    """An instance (client mode, behind the router) serving ``cams``."""
    base = {
        "zenoh.mode": "client",
        "zenoh.listen": [],
        "zenoh.connect": [endpoint(router_port)],
        "zenoh.multicast_scouting": False,
        "device": "cpu",
        "instance": name,
        "detector.auto_mask": False,  # results are compared with SphereFast(model)
    }
    cfg = load_config(cameras=[(c, str(calibs[c])) for c in cams], overrides={**base, **overrides})
    return DetectionService(cfg)


def raw_error(c: DetectorClient, camera: str) -> tuple[str, str]:
    frame = encode_raw_frame(noise_image(REAR_HW, 0))
    replies = list(
        c._session.get(key(camera, "detect"), payload=frame, encoding=RAW_ENCODING, timeout=10)
    )
    assert len(replies) == 1 and replies[0].err is not None, replies
    return decode_error(replies[0].err.payload.to_bytes())


def test_an_instance_going_away_is_retried_not_unknown(calibs, router):
    rear_ref = SphereFast(load_camera(calibs["rear"]), device="cpu")
    img = noise_image(REAR_HW, 3)
    with instance(calibs, router, "gpu0", "front") as a:
        gpu1 = instance(calibs, router, "gpu1", "rear").start()
        with DetectorClient(endpoint(router), mode="client") as c:
            wait_for(lambda: c.services() == ["gpu0", "gpu1"], what="both instances")
            assert_same_keypoints(c.detect("rear", img, timeout=10), rear_ref.detect(img))
            gpu1.close()  # what a kill looks like to the others: its tokens go
            wait_for(lambda: not a._announced.get("rear"), what="gpu0 to see rear go")
            code, message = raw_error(c, "rear")
            assert code == "shutting_down", message  # not unknown_camera: retry
            assert "instance 'gpu1' served it and has gone" in message
            # A detect started now retries (backing off) until gpu1 is back, then answers.
            out: queue.Queue = queue.Queue()

            def ask() -> None:
                try:
                    out.put(c.detect("rear", img, timeout=60))
                except ServiceError as exc:
                    out.put(exc)

            before = a.unserved["rear"]
            t = threading.Thread(target=ask)
            t.start()
            wait_for(lambda: a.unserved["rear"] >= before + 3, what="the client retrying")
            assert out.empty()  # still retrying, not failed at once
            with instance(calibs, router, "gpu1", "rear"):
                t.join(60)
                got = out.get(timeout=10)
            assert not isinstance(got, Exception), got
            assert_same_keypoints(got, rear_ref.detect(img))
            # With gpu1 gone again and a short timeout: DetectTimeoutError, no other error.
            wait_for(lambda: not a._announced.get("rear"), what="gpu1 gone again")
            with pytest.raises(DetectTimeoutError, match="the last reply was shutting_down"):
                c.detect("rear", img, timeout=0.5)
            # A camera nobody ever announced is unknown, at once.
            with pytest.raises(UnknownCameraError, match="no camera 'side'"):
                c.detect("side", img, timeout=30)


def test_same_camera_with_other_settings_is_refused_at_start(calibs, router):
    img = noise_image(SIZE_HW, 4)
    with instance(calibs, router, "gpu0", "front") as a:
        clash = instance(calibs, router, "gpu1", "front", **{"detector.threshold": 35})
        other_lens = instance(calibs, router, "gpu2", "front", **{"detector.ring": "planar"})
        try:
            with pytest.raises(
                CameraClashError,
                match=(
                    r"camera 'front' is already served by instance 'gpu0' with other settings "
                    r"\(threshold: 20 there, 35 here\): give this camera another id, or the same "
                    r"calibration, mask and detector settings to run a replica"
                ),
            ):
                clash.start()
            with pytest.raises(CameraClashError, match="ring: 'shape' there, 'planar' here"):
                other_lens.start()
        finally:
            clash.close()
            other_lens.close()
        with DetectorClient(endpoint(router), mode="client") as c:
            wait_for(lambda: c.services() == ["gpu0"], what="only gpu0 left")
            ref = SphereFast(load_camera(calibs["front"]), device="cpu")
            assert_same_keypoints(c.detect("front", img, timeout=10), ref.detect(img))
        assert a.pipelines["front"].stats()["processed"] >= 1


def test_replicas_with_identical_settings_are_allowed(calibs, router):
    img = noise_image(SIZE_HW, 5)
    ref = SphereFast(load_camera(calibs["front"]), device="cpu")
    with (
        instance(calibs, router, "gpu0", "front") as a,
        instance(calibs, router, "gpu1", "front") as b,
    ):
        with DetectorClient(endpoint(router), mode="client") as c:
            wait_for(lambda: c.services() == ["gpu0", "gpu1"], what="both replicas")
            for _ in range(6):
                assert_same_keypoints(c.detect("front", img, timeout=10), ref.detect(img))
            assert list(c.cameras()) == ["front"]
        served = [p.pipelines["front"].stats().get("processed", 0) for p in (a, b)]
        assert sum(served) >= 6


def test_one_replica_answers_a_plain_query_and_instance_keys_address_one(calibs, router):
    """What docs/wire-format.md tells a non-Python client: a get on the camera's key with
    Zenoh's default target (BEST_MATCHING) reaches exactly one replica, even with no
    consolidation; QueryTarget.ALL reaches both; an instance key reaches that instance."""
    import zenoh

    img = noise_image(SIZE_HW, 6)
    frame = encode_raw_frame(img)
    with (
        instance(calibs, router, "gpu0", "front") as a,
        instance(calibs, router, "gpu1", "front") as b,
        DetectorClient(endpoint(router), mode="client") as c,
    ):
        wait_for(lambda: c.services() == ["gpu0", "gpu1"], what="both replicas")
        s = c._session

        def processed() -> list[int]:
            return [p.pipelines["front"].stats().get("processed", 0) for p in (a, b)]

        for target, replies_each in ((zenoh.QueryTarget.BEST_MATCHING, 1), (None, 1)):
            for _ in range(8):
                extra = {} if target is None else {"target": target}
                replies = list(
                    s.get(
                        key("front", "detect"),
                        payload=frame,
                        encoding=RAW_ENCODING,
                        consolidation=zenoh.ConsolidationMode.NONE,
                        timeout=10,
                        **extra,
                    )
                )
                assert [r.ok is not None for r in replies] == [True] * replies_each
        assert sum(processed()) == 16  # each query detected once, not once per replica
        before = processed()
        both = list(
            s.get(
                key("front", "detect"),
                payload=frame,
                encoding=RAW_ENCODING,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=10,
            )
        )
        assert [r.ok is not None for r in both] == [True, True]
        assert [x - y for x, y in zip(processed(), before, strict=True)] == [1, 1]
        for name, svc in (("gpu0", a), ("gpu1", b)):
            before = processed()
            got = c.detect("front", img, instance=name, timeout=10)
            assert_same_keypoints(got, SphereFast(load_camera(calibs["front"])).detect(img))
            delta = [x - y for x, y in zip(processed(), before, strict=True)]
            assert delta == ([1, 0] if svc is a else [0, 1])
            assert c.info("front", instance=name)["instance"] == name
        digests = {c.info("front", instance=n)["settings_digest"] for n in ("gpu0", "gpu1")}
        assert len(digests) == 1 and len(digests.pop()) == 64
        # a session of its own: a liveliness get through a session that also holds a
        # liveliness subscriber on the same keys (the client's replica tracker) sometimes
        # comes back empty in zenoh 1.10's client mode
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("connect/endpoints", json.dumps([endpoint(router)]))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(cfg) as raw:
            tokens = list(raw.liveliness().get("spherefast/v1/front/service/*", timeout=5))
        from spherefast_service.keys import parse_camera_liveliness

        assert sorted(parse_camera_liveliness(str(t.ok.key_expr)) for t in tokens) == [
            ("front", "gpu0"),
            ("front", "gpu1"),
        ]
        assert instance_key("front", "detect", "gpu0") == "spherefast/v1/front/instance/gpu0/detect"
    # An instance that has gone: its key gets an error reply, not silence.
    with (
        instance(calibs, router, "gpu0", "front"),
        DetectorClient(endpoint(router), mode="client") as c,
    ):
        wait_for(lambda: c.services() == ["gpu0"], what="gpu0 alone")
        replies = list(
            c._session.get(
                instance_key("front", "detect", "gpu1"),
                payload=frame,
                encoding=RAW_ENCODING,
                timeout=10,
            )
        )
        assert len(replies) == 1 and replies[0].err is not None
        code, message = decode_error(replies[0].err.payload.to_bytes())
        assert code == "shutting_down" and "instance 'gpu1'" in message, message
