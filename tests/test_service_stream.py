"""Stream path, recording, restart and scale-out, over real Zenoh sessions on loopback."""

from __future__ import annotations

import queue
import threading

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from service_testing import (
    SIZE_HW,
    DetectionService,
    GatedFactory,
    assert_same_keypoints,
    client,
    endpoint,
    free_port,
    noise_image,
    router_session,
    service_config,
    wait_for,
    write_calibrations,
)

from spherefast_service.client import DetectorClient, UnknownCameraError
from spherefast_service.codec.messages import decode_keypoints_proto
from spherefast_service.config import load_config
from spherefast_warp import SphereFast
from spherefast_warp.camera import load as load_camera


@pytest.fixture(scope="module")
def calibs(tmp_path_factory):
    return write_calibrations(tmp_path_factory.mktemp("calib"))


@pytest.fixture(scope="module")
def reference(calibs):
    return SphereFast(load_camera(calibs["front"]), device="cpu")


def test_published_frames_come_back_as_keypoints(calibs, reference, tmp_path):
    port = free_port()
    record = tmp_path / "out.mcap"
    cfg = service_config({"front": calibs["front"]}, port, record=str(record))
    results: queue.Queue = queue.Queue()
    images = [noise_image(SIZE_HW, s) for s in range(5)]
    with DetectionService(cfg) as svc, client(port) as c:
        with c.subscribe("front", results.put):
            # Zenoh routes the subscription asynchronously: publish until the first result.
            first = None
            while first is None:
                c.publish("front", images[0], sequence=100, stamp_ns=5_000)
                try:
                    first = results.get(timeout=0.5)
                except queue.Empty:
                    continue
            assert (first.sequence, first.stamp_ns) == (100, 5_000)
            for i, img in enumerate(images[1:], start=101):
                c.publish("front", img, sequence=i, stamp_ns=5_000 + i)  # one at a time: no drops
                got = results.get(timeout=10)
                while got.sequence == 100:  # a late result of the routing loop's frames
                    got = results.get(timeout=10)
                assert (got.sequence, got.stamp_ns) == (i, 5_000 + i)
                assert_same_keypoints(got, reference.detect(img))
        # A request is recorded too.
        c.detect("front", images[0], sequence=999, timeout=10)
    processed = svc.pipelines["front"].stats()["processed"]  # final once the service closed
    with open(record, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        by_topic: dict[str, list] = {}
        for _, channel, message in reader.iter_messages():
            by_topic.setdefault(channel.topic, []).append(message)
    assert len(by_topic["front/keypoints"]) == processed
    assert len(by_topic["front/annotations"]) == processed
    seqs = [decode_keypoints_proto(m.data).sequence for m in by_topic["front/keypoints"]]
    assert seqs[-5:] == [101, 102, 103, 104, 999]


def test_stream_keeps_the_newest_frames_and_counts_drops(calibs):
    port = free_port()
    factory = GatedFactory()
    cfg = service_config({"front": calibs["front"]}, port, stream_queue=2)
    img = noise_image(SIZE_HW, 1)
    results: queue.Queue = queue.Queue()
    with DetectionService(cfg, detector_factory=factory) as svc, client(port) as c:
        det = factory.detectors["front"]
        pipe = svc.pipelines["front"]
        with c.subscribe("front", results.put):
            c.publish("front", img, sequence=0)
            wait_for(lambda: pipe.stats().get("processed"), what="the first frame")
            results.get(timeout=10)
            det.entered.get(timeout=10)  # frame 0's entry
            det.gate.clear()
            c.publish("front", img, sequence=1)
            det.entered.get(timeout=10)  # frame 1 now holds the detector
            for seq in range(2, 12):
                c.publish("front", img, sequence=seq)
            wait_for(lambda: pipe.stats()["stream_frames"] == 12, what="frames 2..11 to arrive")
            det.gate.set()
            got = [results.get(timeout=10).sequence]
            while got[-1] != 11:
                got.append(results.get(timeout=10).sequence)
        # The last result is published before the worker counts it processed.
        stats = wait_for(
            lambda: (st := c.info("front")["stats"])["processed"] == 1 + len(got) and st,
            what="the last result counted",
        )
    # Frame 1 holds the detector, at most 2 more wait in the prepare -> detect hand-over
    # and the ring keeps the newest 2: at least 6 of frames 2..11 are dropped, and counted.
    assert got == sorted(got) and got[0] == 1 and 10 in got
    assert len(got) <= 5 and stats["stream_dropped"] == 12 - 1 - len(got) >= 6
    assert stats["processed"] == 1 + len(got)


def test_restart_loses_nothing_answered_and_clients_recover(calibs, reference):
    port = free_port()
    cfg = service_config({"front": calibs["front"]}, port)
    images = [noise_image(SIZE_HW, s) for s in range(3)]
    expected = [reference.detect(im) for im in images]
    answers: queue.Queue = queue.Queue()

    def worker(w: int) -> None:
        with client(port) as c:
            for i in range(20):
                try:
                    answers.put((i % 3, c.detect("front", images[i % 3], timeout=30)))
                except Exception as exc:  # recorded, so the assertion below names it
                    answers.put((i % 3, exc))

    svc = DetectionService(cfg).start()
    threads = [threading.Thread(target=worker, args=(w,)) for w in range(2)]
    for t in threads:
        t.start()
    seen = [answers.get(timeout=30) for _ in range(5)]
    svc.close()  # what is queued is answered; new requests find no queryable and retry
    svc = DetectionService(cfg).start()
    try:
        for t in threads:
            t.join(90)
    finally:
        svc.close()
    seen += [answers.get_nowait() for _ in range(answers.qsize())]
    assert len(seen) == 40
    for k, got in seen:
        assert not isinstance(got, Exception), got
        assert_same_keypoints(got, expected[k])


def test_two_instances_behind_a_router(calibs, reference):
    router_port = free_port()
    router = router_session(router_port)
    try:
        base = {
            "zenoh.mode": "client",
            "zenoh.listen": [],
            "zenoh.connect": [endpoint(router_port)],
            "zenoh.multicast_scouting": False,
            "device": "cpu",
        }
        cfg_a = load_config(
            cameras=[("front", str(calibs["front"]))], overrides={**base, "instance": "gpu0"}
        )
        cfg_b = load_config(
            cameras=[("rear", str(calibs["rear"]))], overrides={**base, "instance": "gpu1"}
        )
        with DetectionService(cfg_a), DetectionService(cfg_b):
            with DetectorClient(endpoint(router_port), mode="client") as c:
                wait_for(lambda: c.services() == ["gpu0", "gpu1"], what="both liveliness tokens")
                cams = c.cameras()
                assert {k: v["instance"] for k, v in cams.items()} == {
                    "front": "gpu0",
                    "rear": "gpu1",
                }
                img = noise_image(SIZE_HW, 4)
                assert_same_keypoints(c.detect("front", img, timeout=10), reference.detect(img))
                rear = c.detect("rear", noise_image((256, 288), 4), timeout=10)
                assert rear.image_size_hw == (256, 288)
                with pytest.raises(UnknownCameraError, match="no camera 'side'"):
                    c.detect("side", img, timeout=10)
            with DetectorClient(endpoint(router_port), mode="client") as c:
                assert c.services() == ["gpu0", "gpu1"]
        with DetectorClient(endpoint(router_port), mode="client") as c:
            wait_for(lambda: c.services() == [], what="the tokens to go")
    finally:
        router.close()


def test_stream_samples_are_typed_stamped_and_echo_the_attachment(calibs, reference):
    """What a non-Python subscriber sees: keypoints as spherefast.v1.Keypoints and the
    overlay as foxglove.ImageAnnotations, each with the Zenoh encoding, the service's HLC
    timestamp and the frame's attachment; a sensor_msgs CDR frame is taken as well."""
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

    from spherefast_service.codec import (
        ANNOTATIONS_ENCODING,
        KEYPOINTS_ENCODING,
        ROS_RAW_ENCODING,
        WireAttachment,
        decode_keypoints,
        encode_raw_frame,
    )
    from spherefast_service.keys import key

    port = free_port()
    cfg = service_config({"front": calibs["front"]}, port)
    img = noise_image(SIZE_HW, 7)
    want = reference.detect(img)
    samples: queue.Queue = queue.Queue()
    with DetectionService(cfg), client(port) as c:
        s = c._session
        subs = [
            s.declare_subscriber(key("front", leaf), samples.put)
            for leaf in ("keypoints", "annotations")
        ]
        try:
            got: dict[str, object] = {}
            seq = 500
            while len(got) < 2:  # publish until both subscriptions are routed
                seq += 1
                att = WireAttachment(seq, 42, 0).encode()
                s.put(
                    key("front", "image"),
                    encode_raw_frame(img, stamp_ns=1234, cdr=True),
                    encoding=ROS_RAW_ENCODING,
                    attachment=att,
                )
                try:
                    while True:
                        sample = samples.get(timeout=0.5)
                        got[str(sample.key_expr).rsplit("/", 1)[1]] = (sample, att)
                except queue.Empty:
                    pass
        finally:
            for sub in subs:
                sub.undeclare()
    (kp, kp_att), (ann, ann_att) = got["keypoints"], got["annotations"]
    assert str(kp.encoding) == KEYPOINTS_ENCODING and str(ann.encoding) == ANNOTATIONS_ENCODING
    assert kp.timestamp is not None and ann.timestamp is not None
    assert kp.attachment.to_bytes() == kp_att and ann.attachment.to_bytes() == ann_att
    msg = decode_keypoints(kp.payload.to_bytes(), str(kp.encoding))
    assert msg.sequence == WireAttachment.decode(kp_att).sequence and msg.stamp_ns == 1234
    assert_same_keypoints(msg, want)
    overlay = ImageAnnotations.FromString(ann.payload.to_bytes())
    assert len(overlay.points[0].points) == len(want)
