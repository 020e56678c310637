"""KeypointRecorder: what it writes, how often it flushes, and that it always finalises."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from test_mcap_fixtures import frames

from spherefast_service.codec import (
    COMPRESSED_SCHEMA,
    Frame,
    encode_compressed_frame,
    encode_keypoints,
)
from spherefast_service.codec.messages import decode_keypoints_proto, keypoints_message
from spherefast_service.recorder import KeypointRecorder, RecorderError
from spherefast_warp import Keypoints


def _kps(n: int, seed: int = 0) -> Keypoints:
    rng = np.random.default_rng(seed)
    b = rng.normal(size=(n, 3))
    return Keypoints(
        xy=rng.uniform(0, 40, (n, 2)).astype(np.float32),
        bearings=(b / np.linalg.norm(b, axis=1, keepdims=True)).astype(np.float32),
        scores=rng.uniform(1, 50, n).astype(np.float32),
        pixels=np.zeros((n, 2), np.int32),
        truncated=False,
        total=n,
        image_size_hw=(48, 64),
    )


def _frame(i: int, **kw) -> Frame:
    return Frame(image=frames(1, seed=i)[0], frame_id="cam", sequence=i, stamp_ns=1000 + i, **kw)


def _messages(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        for schema, channel, msg in make_reader(fh).iter_messages():
            out.setdefault(channel.topic, []).append((schema, channel, msg))
    return out


def test_writes_keypoints_annotations_and_metadata(tmp_path: Path) -> None:
    out = tmp_path / "rec.mcap"
    sent = []
    with KeypointRecorder(out) as rec:
        for i in range(3):
            kps = _kps(5 + i, seed=i)
            sent.append(
                keypoints_message(
                    kps, frame_id="cam", sequence=i, stamp_ns=1000 + i, settings={"threshold": 20}
                )
            )
            # the spherefast.v1.Keypoints bytes the service publishes are accepted too (frame 1)
            payload = encode_keypoints(sent[-1])[0] if i == 1 else sent[-1]
            rec.write("cam0", _frame(i), payload, kps, log_time_ns=5000 + i)
        rec.add_metadata("spherefast.detector", {"threshold": 20, "ring": "circle"})
    msgs = _messages(out)
    assert sorted(msgs) == ["cam0/annotations", "cam0/keypoints"]
    schema, channel, _ = msgs["cam0/keypoints"][0]
    assert (schema.name, schema.encoding, channel.message_encoding) == (
        "spherefast.v1.Keypoints",
        "protobuf",
        "protobuf",
    )
    assert [m.log_time for _, _, m in msgs["cam0/keypoints"]] == [5000, 5001, 5002]
    for want, (_, _, m) in zip(sent, msgs["cam0/keypoints"], strict=True):
        got = decode_keypoints_proto(m.data)
        np.testing.assert_array_equal(got.xy, want.xy)
        np.testing.assert_array_equal(got.bearings, want.bearings)
        np.testing.assert_array_equal(got.scores, want.scores)
        assert (got.sequence, got.stamp_ns, got.frame_id, got.settings) == (
            want.sequence,
            want.stamp_ns,
            "cam",
            {"threshold": 20},
        )
    ann_schema, _, ann_msg = msgs["cam0/annotations"][1]
    assert ann_schema.name == "foxglove.ImageAnnotations"
    ann = ImageAnnotations.FromString(ann_msg.data)
    np.testing.assert_allclose(
        [(p.x, p.y) for p in ann.points[0].points], _kps(6, 1).xy + 0.5, rtol=1e-6
    )
    assert ann.points[0].timestamp.ToNanoseconds() == 1001
    with open(out, "rb") as fh:
        (meta,) = list(make_reader(fh).iter_metadata())
    assert meta.name == "spherefast.detector"
    assert meta.metadata == {"threshold": "20", "ring": "circle"}
    assert json.loads(meta.metadata["threshold"]) == 20


def test_record_frames_keeps_the_received_message(tmp_path: Path) -> None:
    out = tmp_path / "rec.mcap"
    img = frames(1)[0]
    schema_name, message = COMPRESSED_SCHEMA, encode_compressed_frame(img, "png", stamp_ns=9)
    kps = _kps(2)
    with KeypointRecorder(out, record_frames=True) as rec:
        rec.write(
            "a",
            Frame(image=img, stamp_ns=9, schema=schema_name, message=message),
            keypoints_message(kps),
            kps,
            10,
        )
        rec.write("b", Frame(image=img, stamp_ns=9), keypoints_message(kps), kps, 10)
    msgs = _messages(out)
    schema, _, m = msgs["a"][0]
    assert schema.name == "foxglove.CompressedImage" and m.data == message
    assert CompressedImage.FromString(m.data).format == "png"
    schema, _, m = msgs["b"][0]
    raw = RawImage.FromString(m.data)
    assert schema.name == "foxglove.RawImage" and raw.encoding == "mono8"
    np.testing.assert_array_equal(np.frombuffer(raw.data, np.uint8).reshape(48, 64), img)


def test_flushes_so_a_killed_process_loses_nothing(tmp_path: Path) -> None:
    """flush_interval_s=0 flushes after every frame: the unfinished file reads back whole."""
    from spherefast_service.mcap_input import McapImageReader

    out = tmp_path / "rec.mcap"
    rec = KeypointRecorder(out, flush_interval_s=0.0)
    for i in range(3):
        rec.write("cam0", _frame(i), keypoints_message(_kps(1), sequence=i), None, 100 + i)
    reader = McapImageReader(out, include_raw=True)  # read while still open
    got = [
        decode_keypoints_proto(m.record.data).sequence
        for m in reader
        if m.channel.topic == "cam0/keypoints"
    ]
    assert got == [0, 1, 2]
    assert not reader.report.complete  # no footer yet
    rec.close()
    assert len(_messages(out)["cam0/keypoints"]) == 3


def test_close_is_idempotent_and_final(tmp_path: Path) -> None:
    rec = KeypointRecorder(tmp_path / "r.mcap", atomic=True)
    assert (tmp_path / "r.mcap.partial").exists() and not (tmp_path / "r.mcap").exists()
    rec.close()
    rec.close()
    assert (tmp_path / "r.mcap").exists() and not (tmp_path / "r.mcap.partial").exists()
    with pytest.raises(RecorderError, match="is closed"):
        rec.write("cam0", _frame(0), keypoints_message(_kps(1)), None, 0)
    with pytest.raises(RecorderError, match="is closed"):
        rec.add_metadata("x", {})


def test_exception_inside_with_still_finalises(tmp_path: Path) -> None:
    out = tmp_path / "r.mcap"
    with pytest.raises(RuntimeError, match="boom"), KeypointRecorder(out) as rec:
        rec.write("cam0", _frame(0), keypoints_message(_kps(1), sequence=4), None, 1)
        raise RuntimeError("boom")
    (got,) = [decode_keypoints_proto(m.data) for _, _, m in _messages(out)["cam0/keypoints"]]
    assert got.sequence == 4


def test_discard_and_unwritable_path(tmp_path: Path) -> None:
    rec = KeypointRecorder(tmp_path / "d.mcap", atomic=True)
    rec.discard()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RecorderError, match="cannot create"):
        KeypointRecorder(tmp_path / "missing" / "x.mcap")


def test_annotations_without_keypoints() -> None:
    from spherefast_service.recorder import annotations_message

    msg = ImageAnnotations.FromString(annotations_message(_kps(0), 7).SerializeToString())
    assert len(msg.points) == 1 and len(msg.points[0].points) == 0
    assert msg.points[0].timestamp.ToNanoseconds() == 7


def test_ros2_profile_records_a_bag_with_frames_as_sensor_msgs(tmp_path: Path) -> None:
    """The service's ``--record`` in the ROS 2 profile: frames become sensor_msgs images."""
    from rosbags.highlevel import AnyReader

    out = tmp_path / "rec.mcap"
    img = frames(1)[0]
    schema_name, png = COMPRESSED_SCHEMA, encode_compressed_frame(img, "png", stamp_ns=9)
    kps = _kps(3)
    with KeypointRecorder(out, record_frames=True, profile="ros2") as rec:
        rec.write(
            "front",
            Frame(image=img, stamp_ns=9, frame_id="f", schema=schema_name, message=png),
            keypoints_message(kps),
            kps,
            10,
        )
        rec.write("rear", _frame(1), keypoints_message(kps, sequence=1), kps, 11)
    with AnyReader([out]) as bag:
        got = {c.topic: bag.deserialize(raw, c.msgtype) for c, _, raw in bag.messages()}
        types = {c.topic: c.msgtype for c in bag.connections}
    assert types["/front"] == "sensor_msgs/msg/CompressedImage"
    assert types["/rear"] == "sensor_msgs/msg/Image"
    assert types["/front/keypoints"] == "spherefast_msgs/msg/Keypoints"
    assert got["/front"].format == "png"
    assert got["/front"].data.tobytes() == CompressedImage.FromString(png).data
    np.testing.assert_array_equal(got["/rear"].data.reshape(48, 64), _frame(1).image)
    assert got["/rear"].encoding == "mono8" and got["/rear"].header.frame_id == "cam"
    np.testing.assert_array_equal(got["/rear/keypoints"].positions.reshape(-1, 2), kps.xy)


def test_unknown_profile_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="profile is 'ros1', expected one of foxglove, ros2"):
        KeypointRecorder(tmp_path / "x.mcap", profile="ros1")
