"""``replay``: topic -> camera names, frame payloads per input kind, timing, real Zenoh."""

from __future__ import annotations

import queue
import threading
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh
from loopback import free_port
from mcap_ros2.writer import Writer as Ros2Writer
from test_mcap_fixtures import KINDS, PERIOD, T0, frames, write_kind, write_ros2

from spherefast_service.codec import WireAttachment, decode_frame
from spherefast_service.mcap_input import McapImageReader
from spherefast_service.replay import ReplayError, camera_name, frame_payload, run_replay
from spherefast_service.ros_images import ROS_IMAGE_MSGDEF, array_to_ros_image


@pytest.mark.parametrize(
    ("topic", "name"),
    [
        ("/front/image_raw", "front"),
        ("/rear/image_raw/compressed", "rear"),
        ("/rig/left/image/compressed", "rig_left"),
        ("camera", "camera"),
        ("/image_raw", "camera"),
        ("/a b/c:d/image", "a_b_c_d"),
    ],
)
def test_camera_name(topic: str, name: str) -> None:
    assert camera_name(topic) == name


@pytest.mark.parametrize("kind", KINDS)
def test_frame_payload_decodes_to_the_recorded_image(tmp_path: Path, kind: str) -> None:
    imgs = frames(2)
    src = write_kind(kind, tmp_path / "in.mcap", imgs)
    for i, msg in enumerate(McapImageReader(src)):
        payload, encoding = frame_payload(msg)
        frame = decode_frame(payload, encoding)
        np.testing.assert_array_equal(frame.image, imgs[i])
        assert (frame.stamp_ns, frame.frame_id) == (msg.stamp_ns, "cam")
        as_recorded = (
            kind.endswith("pb")
            or msg.channel.message_encoding == "cdr"
            and (msg.schema.name.startswith("sensor_msgs/"))
        )
        if as_recorded:  # Foxglove protobuf and sensor_msgs CDR travel byte for byte
            assert payload == msg.record.data
        if "png" in kind or "compressed" in kind:  # compressed stays compressed
            assert frame.schema.endswith("CompressedImage"), (kind, frame.schema)


class _Publisher:
    def __init__(self, sent: list, clock: list) -> None:
        self.sent, self.clock = sent, clock
        self.matching_status = type("S", (), {"matching": True})()

    def put(self, payload: bytes, *, encoding: str, attachment: bytes) -> None:
        self.sent.append((self.clock[0], payload, encoding, attachment))

    def undeclare(self) -> None:
        pass


class _Session:
    def __init__(self, clock: list) -> None:
        self.sent: list = []
        self.keys: list[str] = []
        self.clock = clock

    def declare_publisher(self, key: str) -> _Publisher:
        self.keys.append(key)
        return _Publisher(self.sent, self.clock)

    def declare_subscriber(self, key: str, callback) -> _Publisher:
        return _Publisher([], self.clock)  # nothing comes back: no service here


@pytest.mark.parametrize("rate", [1.0, 2.5, None])
def test_original_timing_scaled_by_rate(tmp_path: Path, rate: float | None) -> None:
    src = write_ros2(tmp_path / "in.mcap", frames(4))
    clock = [100.0]

    def sleep(dt: float) -> None:
        clock[0] += dt

    session = _Session(clock)
    summary = run_replay(
        str(src), session, rate=rate, clock=lambda: clock[0], sleep=sleep, drain_s=0.0, log=None
    )
    assert session.keys == ["spherefast/v1/cam/image"]
    assert summary.published == {"cam": 4} and summary.complete
    times = np.array([t for t, *_ in session.sent]) - 100.0
    expected = np.arange(4) * PERIOD / 1e9 / rate if rate else np.zeros(4)
    np.testing.assert_allclose(times, expected, atol=1e-9)
    assert [WireAttachment.decode(a).sequence for *_, a in session.sent] == [0, 1, 2, 3]
    assert {e for _, _, e, _ in session.sent} == {"application/cdr;sensor_msgs/msg/Image"}


def test_replay_errors(tmp_path: Path) -> None:
    src = write_ros2(tmp_path / "a.mcap", frames(1))
    with pytest.raises(ReplayError, match="--rate must be positive"):
        run_replay(str(src), _Session([0.0]), rate=0.0, log=None)
    bad = tmp_path / "x.txt"
    bad.write_text("not mcap")
    with pytest.raises(ReplayError, match="is not an MCAP file"):
        run_replay(str(bad), _Session([0.0]), log=None)
    two = tmp_path / "two.mcap"
    with open(two, "wb") as fh:
        w = Ros2Writer(fh)
        schema = w.register_msgdef("sensor_msgs/msg/Image", ROS_IMAGE_MSGDEF)
        for topic in ("/cam/image_raw", "/cam/image"):
            msg = array_to_ros_image(frames(1)[0], stamp_ns=T0, frame_id="cam")
            w.write_message(topic, schema, msg, log_time=T0)
        w.finish()
    with pytest.raises(ReplayError, match="both map to camera 'cam'"):
        run_replay(str(two), _Session([0.0]), rate=None, log=None)
    summary = run_replay(
        str(two), _Session([0.0]), rate=None, log=None, drain_s=0.0, cameras={"/cam/image": "other"}
    )
    assert summary.published == {"cam": 1, "other": 1}
    with pytest.raises(ReplayError, match="the camera name contains '/'"):
        run_replay(
            str(two), _Session([0.0]), rate=None, log=None, cameras={"/cam/image": "rig/left"}
        )


def _config(listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", f'["{listen}"]')
    if connect:
        conf.insert_json5("connect/endpoints", f'["{connect}"]')
    return conf


def test_replay_over_zenoh_loopback(tmp_path: Path) -> None:
    imgs = frames(3)
    src = write_kind("fg-png-pb", tmp_path / "in.mcap", imgs)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got: queue.Queue = queue.Queue()
    with zenoh.open(_config(listen=endpoint)) as service_side:
        sub = service_side.declare_subscriber(
            "spherefast/v1/*/image",
            lambda s: got.put((str(s.key_expr), s.payload.to_bytes(), str(s.encoding))),
        )
        with zenoh.open(_config(connect=endpoint)) as replayer:
            summary = run_replay(str(src), replayer, rate=None, wait_s=10.0, drain_s=0.0, log=None)
        received = [got.get(timeout=10.0) for _ in range(3)]
        sub.undeclare()
    assert summary.published == {"cam": 3}
    assert {k for k, _, _ in received} == {"spherefast/v1/cam/image"}
    for i, (_, payload, encoding) in enumerate(received):
        assert encoding == "application/protobuf;foxglove.CompressedImage"
        frame = decode_frame(payload, encoding)
        np.testing.assert_array_equal(frame.image, imgs[i])
        assert frame.stamp_ns == T0 + i * PERIOD + 7


# Item 11 of issue 17: say what the service dropped; --wait drops nothing ----------------


@pytest.fixture(scope="module")
def front_recording(tmp_path_factory) -> Path:
    from service_testing import SIZE_HW, noise_image

    folder = tmp_path_factory.mktemp("replay")
    imgs = [noise_image(SIZE_HW, s % 5) for s in range(30)]
    return write_ros2(folder / "front.mcap", imgs, topic="/front/image_raw")


@pytest.fixture(scope="module")
def front_calib(tmp_path_factory) -> dict[str, Path]:
    from service_testing import write_calibrations

    return {"front": write_calibrations(tmp_path_factory.mktemp("calib"))["front"]}


class _CountingSession:
    """A Zenoh session whose publishers set :attr:`sent_all` after ``n`` puts."""

    def __init__(self, session, n: int) -> None:
        self._session, self._left = session, n
        self.sent_all = threading.Event()

    def declare_publisher(self, key: str):
        pub, outer = self._session.declare_publisher(key), self

        class Counting:
            def put(self, payload: bytes, **kwargs) -> None:
                pub.put(payload, **kwargs)
                outer._left -= 1
                if outer._left == 0:
                    outer.sent_all.set()

            def __getattr__(self, name: str):
                return getattr(pub, name)

        return Counting()

    def __getattr__(self, name: str):
        return getattr(self._session, name)


def test_max_rate_replay_says_how_many_frames_the_service_dropped(front_recording, front_calib):
    """Before: 'sent 30 frames' while the service processed 6, and no word of the rest."""
    from service_testing import DetectionService, GatedFactory, free_port, service_config
    from service_testing import endpoint as ep

    port = free_port()
    factory = GatedFactory()
    with DetectionService(service_config(front_calib, port), detector_factory=factory) as svc:
        det, pipe = factory.detectors["front"], svc.pipelines["front"]
        det.gate.clear()  # the service falls behind: its stream ring keeps the newest 2
        with zenoh.open(_config(connect=ep(port))) as replayer:
            counting = _CountingSession(replayer, 30)
            # Opened once every frame is sent: the replay is then waiting for results.
            opener = threading.Thread(target=lambda: (counting.sent_all.wait(60), det.gate.set()))
            opener.start()
            try:
                summary = run_replay(
                    str(front_recording), counting, rate=None, wait_s=10.0, log=None
                )
            finally:
                det.gate.set()
                opener.join(30)
        stats = pipe.stats()
    assert summary.published == {"front": 30}
    assert summary.answered["front"] == stats["processed"] < 30
    # Every frame not answered was dropped by the service's stream queue, or (under load)
    # by Zenoh's congestion control before it reached the service.
    lost_on_the_way = 30 - stats["stream_frames"]
    assert summary.unanswered == {"front": stats.get("stream_dropped", 0) + lost_on_the_way}
    last = summary.lines()[-1]
    assert f"{summary.unanswered['front']} frames got no result (front: " in last
    assert "replay --wait" in last
    print(last)


def test_wait_mode_waits_for_each_result_and_drops_nothing(front_recording, front_calib):
    from service_testing import DetectionService, GatedFactory, free_port, service_config, wait_for
    from service_testing import endpoint as ep

    port = free_port()
    factory = GatedFactory()
    with DetectionService(service_config(front_calib, port), detector_factory=factory) as svc:
        pipe = svc.pipelines["front"]
        with zenoh.open(_config(connect=ep(port))) as replayer:
            summary = run_replay(
                str(front_recording),
                replayer,
                rate=None,
                wait_s=10.0,
                wait_results=True,
                result_timeout_s=30.0,
                log=None,
            )
        # The service counts a frame just after publishing its result.
        stats = wait_for(lambda: (st := pipe.stats())["processed"] == 30 and st, what="counts")
    assert summary.published == summary.answered == {"front": 30}
    assert summary.unanswered == {}
    assert stats["processed"] == 30 and stats.get("stream_dropped", 0) == 0
    assert summary.lines()[-1] == "the service answered all 30 frames"


def test_replay_cli_flags(tmp_path: Path) -> None:
    import argparse

    from spherefast_service.replay import ReplaySummary, add_replay_arguments

    p = argparse.ArgumentParser()
    add_replay_arguments(p)
    args = p.parse_args(
        ["in.mcap", "--max-rate", "--wait", "--result-timeout", "3", "--subscriber-timeout", "0"]
    )
    assert (args.wait, args.result_timeout, args.subscriber_timeout) == (True, 3.0, 0.0)
    none_back = ReplaySummary(published=Counter(front=5))
    assert "no result came back" in none_back.lines()[-1]
