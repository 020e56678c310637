"""The Foxglove live view, checked by an independent client: Foxglove's own
``@foxglove/ws-protocol`` under node, decoding with protobufjs from the advertised schemas
(tests/js). The client's packages come from the npm registry by ``npm ci`` into a
temporary folder (cache included), pinned by tests/js/package-lock.json.
"""

from __future__ import annotations

import argparse
import base64
import json
import queue
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

from spherefast_service.codec import COMPRESSED_SCHEMA, RAW_SCHEMA, Frame
from spherefast_service.codec.messages import (
    FOXGLOVE_PIXEL_OFFSET,
    encode_keypoints_proto,
    keypoints_message,
)
from spherefast_service.live_view import LiveView, LiveViewError

JS = Path(__file__).resolve().parent / "js"
T0 = 1_766_400_000_123_456_789  # an image timestamp, ns (2025-12-22)


@pytest.fixture(scope="module")
def js_client(tmp_path_factory) -> Path:
    """tests/js installed by ``npm ci`` into a temporary folder; the client script's path."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are needed for the Foxglove ws-protocol client (tests/js)")
    folder = tmp_path_factory.mktemp("live-view-client")
    for name in ("package.json", "package-lock.json", "live_view_client.js"):
        shutil.copy(JS / name, folder / name)
    done = subprocess.run(
        [npm, "ci", "--no-audit", "--no-fund", "--cache", str(folder / "npm-cache")],
        cwd=folder,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, f"npm ci failed:\n{done.stdout}\n{done.stderr}"
    return folder / "live_view_client.js"


class Viewer:
    """The node client in a subprocess; its JSON lines pumped into :attr:`events`."""

    def __init__(self, script: Path, url: str, *extra: str) -> None:
        self.proc = subprocess.Popen(
            [shutil.which("node") or "node", str(script), url, *extra],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.events: queue.Queue[dict[str, Any] | None] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                self.events.put(json.loads(line))
            except ValueError:
                self.events.put({"event": "error", "message": f"not JSON: {line[:200]!r}"})
        self.events.put(None)

    def next(self, event: str, timeout: float = 30.0) -> dict[str, Any]:
        """The next event of kind ``event`` (others are skipped)."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                got = self.events.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no {event!r} from the viewer in {timeout} s") from None
            if got is None:
                err = self.proc.stderr.read() if self.proc.stderr else ""
                raise AssertionError(f"the viewer exited before a {event!r}: {err}")
            assert got["event"] != "error", got
            if got["event"] == event:
                return got

    def messages(self, n: int, timeout: float = 60.0) -> list[dict[str, Any]]:
        return [self.next("message", timeout) for _ in range(n)]

    def close(self) -> None:
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def raw_frame(image: np.ndarray, seq: int, frame_id: str = "cam") -> Frame:
    msg = RawImage(
        frame_id=frame_id,
        width=image.shape[1],
        height=image.shape[0],
        encoding="mono8",
        step=image.shape[1],
        data=image.tobytes(),
    )
    msg.timestamp.FromNanoseconds(T0 + seq)
    return Frame(image, frame_id, seq, T0 + seq, RAW_SCHEMA, "mono8", msg.SerializeToString())


def jpeg_frame(image: np.ndarray, seq: int, frame_id: str = "cam") -> tuple[Frame, bytes]:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    jpeg = buf.tobytes()
    msg = CompressedImage(frame_id=frame_id, format="jpeg", data=jpeg)
    msg.timestamp.FromNanoseconds(T0 + seq)
    frame = Frame(
        image, frame_id, seq, T0 + seq, COMPRESSED_SCHEMA, "jpeg", msg.SerializeToString()
    )
    return frame, jpeg


def detections(rng: np.random.Generator, n: int, hw: tuple[int, int]) -> SimpleNamespace:
    """Detector-shaped keypoints: seeded random pixels, unit bearings, scores."""
    xy = (rng.random((n, 2)) * (hw[1] - 1, hw[0] - 1)).astype(np.float32)
    b = rng.normal(size=(n, 3))
    bearings = (b / np.linalg.norm(b, axis=1, keepdims=True)).astype(np.float32)
    scores = rng.uniform(20, 200, n).astype(np.float32)
    return SimpleNamespace(
        xy=xy, bearings=bearings, scores=scores, truncated=False, image_size_hw=hw
    )


def feed(live: LiveView, topic: str, frame: Frame, kps: SimpleNamespace) -> None:
    msg = keypoints_message(
        kps,
        frame_id=frame.frame_id,
        sequence=frame.sequence,
        stamp_ns=frame.stamp_ns,
        settings={"n": 9, "threshold": 20},
    )
    live.write(topic, frame, msg, kps, frame.stamp_ns + 1000)


def f32(values: list[float]) -> np.ndarray:
    return np.asarray(values, np.float64).astype(np.float32)


def test_viewer_decodes_what_was_sent_raw_and_compressed(js_client):
    rng = np.random.default_rng(14)
    hw = (48, 64)
    mono = rng.integers(0, 256, hw, dtype=np.uint8)
    color = rng.integers(0, 256, (*hw, 3), dtype=np.uint8)
    with LiveView(0, queue_size=64) as live, Viewer(js_client, live.url) as viewer:
        assert live.port > 0
        viewer.next("open")
        # The first frame of each topic advertises its channels; the viewer subscribes.
        feed(live, "front", raw_frame(mono, 0), detections(rng, 3, hw))
        feed(live, "rear", jpeg_frame(color, 0)[0], detections(rng, 3, hw))
        adverts = {(a := viewer.next("advertise"))["topic"]: a for _ in range(6)}
        assert live.wait_for_subscriptions(6, timeout=30)
        assert {
            t: (a["encoding"], a["schemaEncoding"], a["schemaName"]) for t, a in adverts.items()
        } == {
            "front": ("protobuf", "protobuf", "foxglove.RawImage"),
            "front/keypoints": ("protobuf", "protobuf", "spherefast.v1.Keypoints"),
            "front/annotations": ("protobuf", "protobuf", "foxglove.ImageAnnotations"),
            "rear": ("protobuf", "protobuf", "foxglove.CompressedImage"),
            "rear/keypoints": ("protobuf", "protobuf", "spherefast.v1.Keypoints"),
            "rear/annotations": ("protobuf", "protobuf", "foxglove.ImageAnnotations"),
        }
        sent: dict[tuple[str, int], Any] = {}
        for seq in (1, 2, 3):
            kps = detections(rng, 5 * seq, hw)
            feed(live, "front", raw_frame(mono, seq), kps)
            frame, jpeg = jpeg_frame(color, seq)
            feed(live, "rear", frame, kps)
            sent["front", seq], sent["rear", seq] = (kps, None), (kps, jpeg)
        assert live.flush(timeout=60)
        got = viewer.messages(18)

    stats = live.stats
    assert (stats.received, stats.dropped, stats.failed) == (8, 0, 0)
    assert stats.shown >= 6 and stats.shown + stats.unwatched == 8
    by = {}
    for m in got:
        if m["topic"].endswith("/keypoints"):
            by[m["topic"], int(m["data"]["sequence"])] = m
    for (topic, seq), (kps, _) in sent.items():
        k = by[f"{topic}/keypoints", seq]
        assert int(k["timestamp"]) == T0 + seq + 1000  # the log time
        d = k["data"]
        np.testing.assert_array_equal(f32(d["positions"]), kps.xy.ravel())
        np.testing.assert_array_equal(f32(d["bearings"]), kps.bearings.ravel())
        np.testing.assert_array_equal(f32(d["scores"]), kps.scores)
        assert (d["height"], d["width"], d["frame_id"]) == (48, 64, "cam")
        assert json.loads(d["settings"]) == {"n": 9, "threshold": 20}
        assert int(d["timestamp"]["seconds"]) * 10**9 + d["timestamp"]["nanos"] == T0 + seq
    anns = [m for m in got if m["topic"].endswith("/annotations")]
    images = [m for m in got if "/" not in m["topic"]]
    assert len(anns) == len(images) == 6
    for m in anns:
        (pts,) = m["data"]["points"]
        stamp = int(pts["timestamp"]["seconds"]) * 10**9 + pts["timestamp"]["nanos"]
        kps = sent[m["topic"].split("/")[0], stamp - T0][0]
        assert pts["type"] == "POINTS"
        xy = np.array([[p["x"], p["y"]] for p in pts["points"]])
        np.testing.assert_array_equal(xy, kps.xy.astype(np.float64) + FOXGLOVE_PIXEL_OFFSET)
    for m in images:
        d = m["data"]
        stamp = int(d["timestamp"]["seconds"]) * 10**9 + d["timestamp"]["nanos"]
        data = base64.b64decode(d["data"])
        if m["topic"] == "front":
            assert (d["width"], d["height"], d["encoding"], d["step"]) == (64, 48, "mono8", 64)
            assert data == mono.tobytes()
        else:  # the JPEG as received, not re-encoded
            assert (d["format"], data) == ("jpeg", sent["rear", stamp - T0][1])


def test_viewer_sees_a_schema_change_and_the_stop(js_client):
    rng = np.random.default_rng(7)
    image = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    kps = detections(rng, 2, (16, 16))
    live = LiveView(0)
    with Viewer(js_client, live.url) as viewer:
        feed(live, "cam", raw_frame(image[..., 0].copy(), 0), kps)
        first = {viewer.next("advertise")["topic"]: None for _ in range(3)}
        assert set(first) == {"cam", "cam/keypoints", "cam/annotations"}
        assert live.wait_for_subscriptions(3, timeout=30)
        feed(live, "cam", jpeg_frame(image, 1)[0], kps)  # the camera switches to JPEG
        viewer.next("unadvertise")
        again = viewer.next("advertise")
        assert (again["topic"], again["schemaName"]) == ("cam", "foxglove.CompressedImage")
        live.close()
        viewer.next("close")  # the server went away cleanly
    with pytest.raises(LiveViewError, match="closed"):
        feed(live, "cam", raw_frame(image[..., 0].copy(), 2), kps)
    live.close()  # idempotent
    LiveView(live.port).close()  # the port was released


def test_a_frozen_viewer_does_not_block_the_sink_or_other_viewers(js_client):
    rng = np.random.default_rng(3)
    big = rng.integers(0, 256, (1000, 1000), dtype=np.uint8)  # 1 MB a frame
    kps = detections(rng, 50, big.shape)
    frames = 60  # 60 MB: far more than the frozen viewer's socket buffers hold
    with (
        LiveView(0, queue_size=4, message_backlog_size=6) as live,
        Viewer(js_client, live.url, "--stall-after", "3") as frozen,
        Viewer(js_client, live.url) as healthy,
    ):
        feed(live, "cam", raw_frame(big, 0), kps)
        frozen.next("stalled")
        healthy.next("subscribed")
        assert live.wait_for_subscriptions(6, timeout=30)
        for seq in range(1, frames + 1):
            feed(live, "cam", raw_frame(big, seq), kps)  # never waits
        # The SDK keeps a bounded backlog per client and drops its oldest, so the worker
        # finishes although one viewer reads nothing.
        assert live.flush(timeout=120)
        last = None
        while last != frames:
            m = healthy.next("message", timeout=60)
            if m["topic"] == "cam/keypoints":
                last = int(m["data"]["sequence"])
        s = live.stats
        assert s.received == frames + 1 and s.failed == 0
        assert s.shown + s.dropped + s.unwatched == frames + 1


def test_absent_viewer_encodes_nothing():
    rng = np.random.default_rng(1)
    with LiveView(0) as live:
        for seq in range(5):
            feed(
                live,
                "cam",
                raw_frame(rng.integers(0, 256, (8, 8), np.uint8), seq),
                detections(rng, 1, (8, 8)),
            )
        assert live.flush(timeout=30)
        s = live.stats
    assert (s.received, s.shown, s.unwatched, s.dropped, s.subscriptions) == (5, 0, 5, 0, 0)


def test_port_in_use_is_a_clear_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(
            LiveViewError, match=rf"127\.0\.0\.1:{port}: .*in use .*pick another or 0"
        ):
            LiveView(port)
    with LiveView(0) as live, pytest.raises(LiveViewError, match="in use"):
        LiveView(live.port)


def test_addresses_and_bad_arguments():
    with LiveView(0) as live:
        assert live.url == f"ws://127.0.0.1:{live.port}"
        assert (
            live.open_url
            == f"foxglove://open?ds=foxglove-websocket&ds.url=ws://127.0.0.1:{live.port}"
        )
    with pytest.raises(ValueError, match="port is 70000"):
        LiveView(70000)
    with pytest.raises(ValueError, match="queue_size is 0"):
        LiveView(0, queue_size=0)
    with pytest.raises(LiveViewError, match="cannot start"):
        LiveView(0, host="no-such-host.invalid")


def test_missing_sdk_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "foxglove", None)  # an import of it raises ImportError
    with pytest.raises(LiveViewError, match=r"needs foxglove-sdk .*spherefast\[service,mcap\]"):
        LiveView(0)


def test_keypoints_given_as_protobuf_bytes(js_client):
    """Serialised ``spherefast.v1.Keypoints`` and no detector keypoints (what a recording
    holds): positions and annotation points then come from the bytes."""
    rng = np.random.default_rng(5)
    image = rng.integers(0, 256, (20, 30), dtype=np.uint8)
    with LiveView(0) as live, Viewer(js_client, live.url) as viewer:
        warm_up = keypoints_message(detections(rng, 1, (20, 30)))
        live.write("cam", raw_frame(image, 0), encode_keypoints_proto(warm_up), None, 0)
        assert live.wait_for_subscriptions(3, timeout=30)
        sent = {}
        for seq in (1, 2):
            kps = detections(rng, 4, (20, 30))
            frame = raw_frame(image, seq)
            msg = keypoints_message(kps, frame_id="cam", sequence=seq, stamp_ns=frame.stamp_ns)
            live.write("cam", frame, encode_keypoints_proto(msg), None, frame.stamp_ns)
            sent[seq] = kps
        assert live.flush(timeout=30)
        got = viewer.messages(6)
    topics = sorted(m["topic"] for m in got)
    assert topics == ["cam"] * 2 + ["cam/annotations"] * 2 + ["cam/keypoints"] * 2
    for m in got:
        if m["topic"] == "cam/keypoints":
            kps = sent[int(m["data"]["sequence"])]
            np.testing.assert_array_equal(f32(m["data"]["positions"]), kps.xy.ravel())
        elif m["topic"] == "cam/annotations":
            (pts,) = m["data"]["points"]
            stamp = int(pts["timestamp"]["seconds"]) * 10**9 + pts["timestamp"]["nanos"]
            xy = np.array([[p["x"], p["y"]] for p in pts["points"]])
            want = sent[stamp - T0].xy.astype(np.float64) + FOXGLOVE_PIXEL_OFFSET
            np.testing.assert_array_equal(xy, want)


# The service: serve --foxglove and replay --foxglove -----------------------------------


def test_serve_foxglove_streams_each_answered_frame(js_client, tmp_path):
    """``spherefast-service serve --foxglove 0`` fed frames over Zenoh (loopback, no
    scouting): a viewer decodes each answered frame's image, keypoints and overlay."""
    from service_testing import (
        SIZE_HW,
        ServiceProcess,
        client,
        free_port,
        noise_image,
        serve_args,
        write_calibrations,
    )

    calibs = {"front": write_calibrations(tmp_path)["front"]}
    port = free_port()
    args = serve_args(calibs, port, "--foxglove", "0", log_level="INFO")
    with ServiceProcess(args) as svc:
        line = svc.wait_for_line("Foxglove live view on ws://", timeout=120)
        url = re.search(r"ws://127\.0\.0\.1:\d+", line).group(0)
        assert f"open foxglove://open?ds=foxglove-websocket&ds.url={url}" in line
        svc.wait_ready(120)
        image = noise_image(SIZE_HW, 1)
        with client(port, timeout=30) as det, Viewer(js_client, url) as viewer:
            viewer.next("open")
            det.detect("front", image, sequence=0)  # its result advertises the channels
            topics = {viewer.next("subscribed")["topic"] for _ in range(3)}
            assert topics == {"front", "front/keypoints", "front/annotations"}
            wanted, got = {}, {}
            for seq in range(1, 40):  # the first few may beat the subscriptions
                wanted[seq] = det.detect("front", image, sequence=seq)
                try:
                    while len(got) < 3:
                        m = viewer.next("message", timeout=1.0)
                        got[m["topic"]] = m
                except AssertionError:
                    continue
                break
            assert set(got) == topics
        assert svc.stop() == 0
    assert "Foxglove live view closed:" in "".join(svc.output)
    kp = got["front/keypoints"]["data"]
    want = wanted[int(kp["sequence"])]
    assert len(want.xy) > 0
    np.testing.assert_array_equal(f32(kp["positions"]), want.xy.ravel())
    np.testing.assert_array_equal(f32(kp["scores"]), want.scores)
    (pts,) = got["front/annotations"]["data"]["points"]
    xy = np.array([[p["x"], p["y"]] for p in pts["points"]])
    np.testing.assert_array_equal(xy, want.xy.astype(np.float64) + FOXGLOVE_PIXEL_OFFSET)
    img = got["front"]["data"]
    assert (img["height"], img["width"], img["encoding"]) == (*SIZE_HW, "mono8")
    assert base64.b64decode(img["data"]) == image.tobytes()


def test_replay_foxglove_shows_each_result_with_its_frame(js_client, tmp_path):
    """``run_replay(..., live_view=)``: each result is shown with the frame it answers
    (paired by sequence; a ROS 2 recording's frames as their pixels)."""
    import zenoh
    from service_testing import (
        SIZE_HW,
        DetectionService,
        endpoint,
        free_port,
        noise_image,
        service_config,
        write_calibrations,
    )
    from test_mcap_fixtures import write_ros2

    from spherefast_service.replay import run_replay

    imgs = [noise_image(SIZE_HW, s) for s in range(5)]
    rec = write_ros2(tmp_path / "front.mcap", imgs, topic="/front/image_raw")
    calibs = {"front": write_calibrations(tmp_path / "calib")["front"]}
    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["{endpoint(port)}"]')
    replay = dict(rate=None, wait_s=10.0, wait_results=True, result_timeout_s=60.0, log=None)
    with (
        DetectionService(service_config(calibs, port)),
        zenoh.open(conf) as session,
        LiveView(0) as live,
        Viewer(js_client, live.url) as viewer,
    ):
        first = run_replay(str(rec), session, live_view=live, **replay)
        assert first.answered == {"front": 5}  # the first result advertised the channels
        assert live.wait_for_subscriptions(3, timeout=30) and live.flush(timeout=30)
        mark = time.time_ns()
        second = run_replay(str(rec), session, live_view=live, **replay)
        assert second.answered == {"front": 5}
        assert live.flush(timeout=30)
        got = []
        while len(got) < 15:  # the second replay's messages (the first's came before mark)
            m = viewer.next("message")
            if int(m["timestamp"]) > mark:
                got.append(m)
    stamp = {}  # image timestamp -> the recording's frame index
    for m in got:
        if m["topic"] == "front":
            d = m["data"]
            ts = int(d["timestamp"]["seconds"]) * 10**9 + d["timestamp"]["nanos"]
            index = [i.tobytes() for i in imgs].index(base64.b64decode(d["data"]))
            stamp[ts] = index
    assert sorted(stamp.values()) == [0, 1, 2, 3, 4]
    for m in got:
        if m["topic"] == "front/keypoints":
            d = m["data"]
            ts = int(d["timestamp"]["seconds"]) * 10**9 + d["timestamp"]["nanos"]
            assert stamp[ts] == int(d["sequence"])  # the result sits with its own frame


def test_foxglove_settings_in_the_service_config(tmp_path):
    from service_testing import write_calibrations

    from spherefast_service.cli import add_serve_arguments
    from spherefast_service.config import ConfigError, load_config

    calib = write_calibrations(tmp_path)["front"]
    toml = tmp_path / "service.toml"
    toml.write_text('foxglove_port = 9000\nfoxglove_host = "0.0.0.0"\n')
    cfg = load_config(toml, cameras=[("front", str(calib))])
    assert (cfg.foxglove_port, cfg.foxglove_host) == (9000, "0.0.0.0")
    assert load_config(cameras=[("front", str(calib))]).foxglove_port is None
    with pytest.raises(ConfigError, match="foxglove_port must be in 0..65535"):
        load_config(cameras=[("front", str(calib))], overrides={"foxglove_port": 70000})
    p = argparse.ArgumentParser()
    add_serve_arguments(p)
    assert p.parse_args(["--foxglove"]).foxglove == 8765
    assert p.parse_args(["--foxglove", "0"]).foxglove == 0
    assert p.parse_args([]).foxglove is None
