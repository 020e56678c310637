"""Request/reply path of the service over real Zenoh sessions on loopback.

Each error code gets its own test, and each test checks that the service still answers
a good request afterwards.
"""

from __future__ import annotations

import queue
import re
import threading

import numpy as np
import pytest
from service_testing import (
    SIZE_HW,
    DetectionService,
    GatedFactory,
    assert_same_keypoints,
    client,
    free_port,
    noise_image,
    service_config,
    wait_for,
    write_calibrations,
)

from spherefast_service.client import (
    BadFrameError,
    BadRequestError,
    BusyError,
    DetectTimeoutError,
    InternalError,
    ServiceError,
    ServiceUnreachableError,
    SizeMismatchError,
    TooLargeError,
    UnknownCameraError,
    UnsupportedEncodingError,
    error_from_reply,
)
from spherefast_service.codec import (
    KEYPOINTS_CDR_ENCODING,
    KEYPOINTS_ENCODING,
    RAW_ENCODING,
    ROS_RAW_ENCODING,
    WireAttachment,
    decode_keypoints,
    encode_raw_frame,
)
from spherefast_warp import SphereFast
from spherefast_warp.camera import load as load_camera

REAR_HW = (256, 288)


@pytest.fixture(scope="module")
def calibs(tmp_path_factory):
    return write_calibrations(tmp_path_factory.mktemp("calib"))


@pytest.fixture(scope="module")
def running(calibs):
    """One service (cameras front and rear, CPU, 4 requests in flight) and a client."""
    port = free_port()
    factory = GatedFactory()
    cfg = service_config(calibs, port, request_queue=4, max_pixels=200_000)
    with DetectionService(cfg, detector_factory=factory) as svc, client(port) as c:
        yield svc, c, factory


@pytest.fixture(scope="module")
def references(calibs):
    """In-process detectors with the service's defaults, on the same device."""
    return {cam: SphereFast(load_camera(path), device="cpu") for cam, path in calibs.items()}


def answers_good_request(c, references) -> None:
    img = noise_image(SIZE_HW, 99)
    assert_same_keypoints(c.detect("front", img, timeout=10), references["front"].detect(img))


def test_concurrent_clients_get_in_process_results(running, references):
    svc, _, _ = running
    port = int(svc.config.zenoh.listen[0].rsplit(":", 1)[1])
    images = {
        "front": [noise_image(SIZE_HW, s) for s in range(4)],
        "rear": [noise_image(REAR_HW, 10 + s) for s in range(4)],
    }
    expected = {cam: [references[cam].detect(im) for im in ims] for cam, ims in images.items()}
    results: queue.Queue = queue.Queue()

    def worker(w: int) -> None:
        # Each thread keeps one request in flight: 4 at most per camera, request_queue=4.
        with client(port) as c:
            for i in range(50):
                cam = ("front", "rear")[(w + i) % 2]
                k = (w * 7 + i) % 4
                try:
                    got = c.detect(cam, images[cam][k], sequence=w * 1000 + i, timeout=30)
                except ServiceError as exc:  # recorded, so the assertion below names it
                    got = exc
                results.put((w, i, cam, k, got))

    threads = [threading.Thread(target=worker, args=(w,)) for w in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    answers = [results.get_nowait() for _ in range(results.qsize())]
    assert len(answers) == 200
    for w, i, cam, k, got in answers:
        assert not isinstance(got, Exception), got
        assert got.sequence == w * 1000 + i
        assert_same_keypoints(got, expected[cam][k])


def test_per_request_overrides(running, references):
    _, c, _ = running
    img = noise_image(SIZE_HW, 3)
    got = c.detect("front", img, threshold=40, n=12, timeout=10)
    assert_same_keypoints(got, references["front"].detect(img, threshold=40, n=12))
    assert (got.settings["threshold"], got.settings["n"]) == (40, 12)


def test_per_request_n_selects_the_ring_auto_gives_for_it(running, calibs):
    """The camera is served with ring="auto" (shape for n < 12): a request with n=12 gets
    what a detector built for n=12 gives (auto's circle, rc 3.75), not the start-up ring.

    (The service used to keep the start-up ring: 801 keypoints against 719 in-process.)
    """
    _, c, _ = running
    model = load_camera(calibs["front"])
    img = noise_image(SIZE_HW, 5)
    got = c.detect("front", img, n=12, timeout=10)
    want = SphereFast(model, n=12, device="cpu")
    assert want.settings["ring"] == "circle"
    assert_same_keypoints(got, want.detect(img))
    assert_same_keypoints(got, SphereFast(model, device="cpu").detect(img, n=12))
    assert (got.settings["ring"], got.settings["rc"], got.settings["n"]) == ("circle", 3.75, 12)
    answers_good_request(c, references={"front": SphereFast(model, device="cpu")})


@pytest.mark.parametrize(
    "options",
    [{"nonmax": False}, {"max_keypoints": 25}, {"merge": 0.0, "apex_shift": 0.0}],
)
def test_every_per_frame_option_is_overridable_per_request(running, references, options):
    _, c, _ = running
    img = noise_image(SIZE_HW, 6)
    got = c.detect("front", img, timeout=10, **options)
    assert_same_keypoints(got, references["front"].detect(img, **options))
    assert {k: got.settings[k] for k in options} == options


def test_reply_echoes_frame_metadata_and_timing(running):
    _, c, _ = running
    got = c.detect(
        "rear",
        noise_image(REAR_HW, 1),
        sequence=12345,
        stamp_ns=1_700_000_000_123_456_789,
        frame_id="rear_optical",
        format="png",
        timeout=10,
    )
    assert (got.sequence, got.stamp_ns, got.frame_id) == (
        12345,
        1_700_000_000_123_456_789,
        "rear_optical",
    )
    assert got.timing["total_s"] >= got.timing["detect_s"] > 0


def test_info_and_cameras(running):
    svc, c, _ = running
    info = c.info("front")
    assert (info["camera"], info["instance"], info["image_size_hw"]) == (
        "front",
        svc.instance,
        [240, 320],
    )
    assert info["model"]["type"] == "ocamcalib"
    assert info["detector"]["threshold"] == 20 and info["detector"]["device"] == "cpu"
    assert info["stats"]["requests"] >= info["stats"].get("processed", 0)
    assert c.services() == [svc.instance]
    assert sorted(c.cameras()) == ["front", "rear"]


def test_bad_frame(running, references):
    _, c, _ = running
    with pytest.raises(BadFrameError, match="foxglove.RawImage protobuf does not parse"):
        c.detect("front", b"\xff" * 40, encoding=RAW_ENCODING, timeout=10)
    with pytest.raises(BadFrameError, match="sensor_msgs/msg/Image"):
        c.detect("front", b"\x00\x01\x00\x00" + bytes(3), encoding=ROS_RAW_ENCODING, timeout=10)
    answers_good_request(c, references)


def test_a_frame_without_its_encoding_is_refused_naming_the_four(running, references):
    """The old private envelope, or any payload sent as zenoh/bytes: unsupported_encoding."""
    _, c, _ = running
    frame = encode_raw_frame(noise_image(SIZE_HW, 0))
    replies = list(c._session.get("spherefast/v1/front/detect", payload=frame, timeout=10))
    assert [str(r.err.encoding) for r in replies] == ["application/json"]
    with pytest.raises(UnsupportedEncodingError, match="sensor_msgs/msg/CompressedImage"):
        raise error_from_reply(replies[0].err.payload.to_bytes())
    answers_good_request(c, references)


def test_replies_are_typed_stamped_and_echo_the_attachment(running, references):
    """Protobuf by default, CDR for a CDR frame or reply=cdr; the attachment comes back."""
    import zenoh

    _, c, _ = running
    img = noise_image(SIZE_HW, 5)
    want = references["front"].detect(img)
    att = WireAttachment(sequence=77, stamp_ns=123, request_id=9).encode()
    cases = [
        (RAW_ENCODING, {}, KEYPOINTS_ENCODING),
        (RAW_ENCODING, {"reply": "cdr"}, KEYPOINTS_CDR_ENCODING),
        (ROS_RAW_ENCODING, {}, KEYPOINTS_CDR_ENCODING),
        (ROS_RAW_ENCODING, {"reply": "protobuf"}, KEYPOINTS_ENCODING),
    ]
    for frame_encoding, params, reply_encoding in cases:
        payload = encode_raw_frame(img, cdr=frame_encoding == ROS_RAW_ENCODING)
        sel = zenoh.Selector("spherefast/v1/front/detect", params)
        replies = list(
            c._session.get(
                sel, payload=payload, encoding=frame_encoding, attachment=att, timeout=10
            )
        )
        assert len(replies) == 1 and replies[0].ok is not None, replies
        sample = replies[0].ok
        assert str(sample.encoding) == reply_encoding
        assert sample.attachment.to_bytes() == att
        assert sample.timestamp is not None  # the service's HLC
        got = decode_keypoints(sample.payload.to_bytes(), str(sample.encoding))
        assert got.sequence == 77
        assert_same_keypoints(got, want)
    with pytest.raises(BadRequestError, match="reply='xml'"):
        c.detect("front", img, reply="xml", timeout=10)


def test_query_without_payload_is_a_bad_frame(running, references):
    _, c, _ = running
    replies = list(c._session.get("spherefast/v1/front/detect", timeout=10))
    assert [r.err.payload.to_bytes() for r in replies if r.err] == [
        b'{"code": "bad_frame", "message": "the query carries no frame payload"}'
    ]
    answers_good_request(c, references)


def test_unsupported_encoding(running, references):
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    _, c, _ = running
    msg = RawImage(width=320, height=240, encoding="nv21", step=320, data=bytes(320 * 360))
    with pytest.raises(UnsupportedEncodingError, match="nv21"):
        c.detect("front", msg.SerializeToString(), encoding=RAW_ENCODING, timeout=10)
    answers_good_request(c, references)


def test_too_large(running, references):
    _, c, _ = running
    with pytest.raises(TooLargeError, match="more than 200000 pixels"):
        c.detect("front", np.zeros((500, 500), np.uint8), timeout=10)
    answers_good_request(c, references)


def test_size_mismatch(running, references):
    _, c, _ = running
    with pytest.raises(
        SizeMismatchError, match="frame is 288x256 but camera 'front' is calibrated for 320x240"
    ):
        c.detect("front", noise_image(REAR_HW, 0), timeout=10)
    answers_good_request(c, references)


def test_unknown_camera(running, references):
    _, c, _ = running
    with pytest.raises(UnknownCameraError, match="no camera 'side'"):
        c.detect("side", noise_image(SIZE_HW, 0), timeout=10)
    with pytest.raises(UnknownCameraError, match="no camera 'side'"):
        c.info("side")
    answers_good_request(c, references)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"threshold": 999}, "threshold must be in 1..254"), ({"n": 3}, "9..16")],
)
def test_bad_request_values(running, references, kwargs, match):
    _, c, _ = running
    with pytest.raises(BadRequestError, match=match):
        c.detect("front", noise_image(SIZE_HW, 0), timeout=10, **kwargs)
    answers_good_request(c, references)


@pytest.mark.parametrize(
    ("selector", "match"),
    [
        ("threshold=abc", "threshold must be an integer, got 'abc'"),
        ("colour=red", "unknown per-call option.* 'colour'"),
        ("ring=lens", "ring cannot change per call"),
        ("nonmax=maybe", "nonmax must be true or false"),
    ],
)
def test_bad_request_parameters(running, references, selector, match):
    import zenoh

    from spherefast_service.client import error_from_reply

    _, c, _ = running
    sel = zenoh.Selector("spherefast/v1/front/detect", selector)
    frame = encode_raw_frame(noise_image(SIZE_HW, 0))
    replies = list(c._session.get(sel, payload=frame, encoding=RAW_ENCODING, timeout=10))
    with pytest.raises(BadRequestError, match=match):
        raise error_from_reply(replies[0].err.payload.to_bytes())
    answers_good_request(c, references)


def test_busy_is_retried_with_backoff_and_answered_once_a_slot_frees(running, references):
    """Issue 17 item 8: ``busy`` is retried after jittered, growing pauses until the
    timeout, so a request refused while the queue is full is answered once it frees
    (before, the client raised BusyError at once and callers retried into the overload)."""
    svc, c, factory = running
    det, pipe = factory.detectors["front"], svc.pipelines["front"]
    img = noise_image(SIZE_HW, 5)
    want = references["front"].detect(img)
    det.gate.clear()
    outcomes: queue.Queue = queue.Queue()

    def ask(i: int, timeout: float) -> None:
        try:
            outcomes.put((i, c.detect("front", img, sequence=i, timeout=timeout)))
        except ServiceError as exc:
            outcomes.put((i, exc))

    threads = [threading.Thread(target=ask, args=(0, 30))]
    try:
        threads[0].start()
        det.entered.get(timeout=10)  # request 0 is held: 3 more fit in request_queue=4
        threads += [threading.Thread(target=ask, args=(i, 30)) for i in (1, 2, 3)]
        for t in threads[1:]:
            t.start()
        wait_for(lambda: pipe.stats()["requests_in_flight"] == 4, what="a full queue")
        busy_before = pipe.stats().get("busy", 0)
        # One request times out while the queue stays full: BusyError, after retries.
        short = threading.Thread(target=ask, args=(4, 1.0))
        short.start()
        short.join(30)
        i, exc = outcomes.get(timeout=10)
        assert i == 4 and isinstance(exc, BusyError), exc
        assert "still busy after" in str(exc)
        tries = pipe.stats()["busy"] - busy_before
        assert 2 <= tries <= 40  # backed off: ~8 tries in 1 s, not hundreds
        # One is refused, keeps retrying, and is answered once the slots free.
        late = threading.Thread(target=ask, args=(5, 30))
        late.start()
        threads.append(late)
        wait_for(lambda: pipe.stats()["busy"] >= busy_before + tries + 2, what="retries")
    finally:
        det.gate.set()
    for t in threads:
        t.join(60)
    got = dict(outcomes.get(timeout=10) for _ in range(5))
    assert sorted(got) == [0, 1, 2, 3, 5]
    for i, kps in got.items():
        assert not isinstance(kps, Exception), (i, kps)
        assert kps.sequence == i
        assert_same_keypoints(kps, want)
    answers_good_request(c, references)


def test_backoff_is_full_jitter_exponential_and_capped():
    import random

    from spherefast_service.client import Backoff

    b = Backoff(base=0.01, cap=0.3, rng=random.Random(7))
    delays = [b.next() for _ in range(2000)]
    ceilings = [min(0.3, 0.01 * 2 ** min(k, 60)) for k in range(2000)]
    assert all(0.0 <= d <= top for d, top in zip(delays, ceilings, strict=True))
    tail = delays[10:]  # at the cap: uniform over [0, 0.3]
    assert 0.12 < sum(tail) / len(tail) < 0.18 and max(tail) > 0.27 and min(tail) < 0.03
    assert b.attempts == 2000


def test_detector_fault_is_an_internal_error(running, references):
    _, c, factory = running
    factory.detectors["front"].fail_with = RuntimeError("GPU fell off the bus")
    with pytest.raises(InternalError, match="GPU fell off the bus"):
        c.detect("front", noise_image(SIZE_HW, 0), timeout=10)
    answers_good_request(c, references)


def test_no_reachable_service_is_said_quickly_not_after_the_timeout():
    """Issue 17: nothing listening on the endpoint: the client says so within its
    discovery window (1 s), not after a 30 s DetectTimeoutError; cameras() does not
    silently return {}."""
    port = free_port()
    with client(port) as c:
        with pytest.raises(
            ServiceUnreachableError,
            match=rf"no spherefast service is reachable on "
            rf"tcp/127.0.0.1:{port}: nothing answers there",
        ):
            c.detect("front", noise_image(SIZE_HW, 0), timeout=30)
        with pytest.raises(ServiceUnreachableError):
            c.info("front", timeout=30)
        with pytest.raises(ServiceUnreachableError):
            c.cameras(timeout=30)
    assert issubclass(ServiceUnreachableError, DetectTimeoutError)


@pytest.mark.parametrize("name", ["rig/left", "", "fr*nt", "a$b", "../front"])
def test_camera_names_that_are_not_ids_are_refused_by_the_client(running, name):
    _, c, _ = running
    with pytest.raises(BadRequestError, match="camera name"):
        c.detect(name, noise_image(SIZE_HW, 0), timeout=30)
    with pytest.raises(BadRequestError, match="camera name"):
        c.info(name, timeout=30)
    with pytest.raises(BadRequestError, match="camera name"):
        c.publish(name, noise_image(SIZE_HW, 0))


@pytest.mark.parametrize(
    ("selector", "code", "match"),
    [
        ("spherefast/v1/rig/left/detect", "bad_request", "camera name 'rig/left' contains '/'"),
        ("spherefast/v1/a/b/c/info", "bad_request", "camera name 'a/b/c' contains '/'"),
        ("spherefast/v1/detect", "bad_request", "camera name '' is empty"),
        ("spherefast/v1/side/detect", "unknown_camera", "no camera 'side'"),
        ("spherefast/v1/si$*/detect", "unknown_camera", "no camera matches"),
    ],
)
def test_every_malformed_camera_query_gets_an_error_reply(running, selector, code, match):
    """Issue 17 item 11: a raw Zenoh query for 'rig/left' used to get no reply at all."""
    from spherefast_service.codec import decode_error

    _, c, _ = running
    frame = encode_raw_frame(noise_image(SIZE_HW, 0))
    replies = list(c._session.get(selector, payload=frame, encoding=RAW_ENCODING, timeout=10))
    errors = [decode_error(r.err.payload.to_bytes()) for r in replies if r.err is not None]
    assert len(replies) == 1 and errors[0][0] == code, replies
    assert re.search(match, errors[0][1]), errors


def test_cameras_without_a_mask_file_get_the_automatic_valid_region(tmp_path):
    """On by default (issue 16): `info` says which region the camera's detector uses."""
    calibs = write_calibrations(tmp_path)
    port = free_port()
    config = service_config(calibs, port, **{"detector.auto_mask": None})
    with DetectionService(config):
        with client(port) as c:
            c.detect("front", noise_image(SIZE_HW, 1))
            region = c.info("front")["valid_region"]
    assert region["source"] in ("frames", "calibration")
    assert 0 < region["mask_fraction"] <= 1
