"""``process`` outputs read by other people's tools: rosbags, mcap's decoder factories.

A ROS 2 input must come out as a ROS 2 bag (profile ``ros2``, every channel CDR with a
``ros2msg`` schema and ``offered_qos_profiles``) that rosbags' AnyReader opens and decodes
message by message; a Foxglove input as protobuf channels. Every message of both is also
decoded by the generic loop everyone writes: ``make_reader(f, decoder_factories=[ROS 2,
protobuf]).iter_decoded_messages()``. rosbag2 directories are read as one input.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as BagWriter
from rosbags.typesys import Stores, get_typestore
from ruamel.yaml import YAML
from test_mcap_fixtures import PERIOD, T0, frames, small_model, write_calib, write_foxglove_pb

from spherefast_service.mcap_input import ImageMessage, McapInputError
from spherefast_service.process import EXIT_OK, ProcessOptions, run_process
from spherefast_service.recorder import KeypointRecorder
from spherefast_service.ros_images import (
    ROS_COMPRESSED_IMAGE_MSGDEF,
    ROS_IMAGE_MSGDEF,
    array_to_ros_compressed,
    array_to_ros_image,
)
from spherefast_service.rosbag2 import BagReader, bag_files, image_topics, input_profile
from spherefast_warp import SphereFast

SKEW = 1234  # publish times differ from log times, so that keeping them is visible


def _ros2_input(path: Path, n: int = 3) -> Path:
    """Raw and compressed images plus a non-image topic, publish_time != log_time."""
    imgs = frames(n)
    with open(path, "wb") as fh:
        w = Ros2Writer(fh)
        raw = w.register_msgdef("sensor_msgs/msg/Image", ROS_IMAGE_MSGDEF)
        comp = w.register_msgdef("sensor_msgs/msg/CompressedImage", ROS_COMPRESSED_IMAGE_MSGDEF)
        text = w.register_msgdef("std_msgs/msg/String", "string data\n")
        for i, img in enumerate(imgs):
            t = T0 + i * PERIOD
            w.write_message(
                "/cam/image_raw",
                raw,
                array_to_ros_image(img, stamp_ns=t + 7, frame_id="cam"),
                log_time=t,
                publish_time=t - SKEW,
                sequence=100 + i,
            )
            w.write_message(
                "/cam2/image_raw/compressed",
                comp,
                array_to_ros_compressed(img, stamp_ns=t + 9, frame_id="cam2", fmt="png"),
                log_time=t + 1,
                publish_time=t + 1 - SKEW,
                sequence=200 + i,
            )
            w.write_message(
                "/note",
                text,
                {"data": f"frame {i}"},
                log_time=t + 2,
                publish_time=t + 2,
                sequence=i,
            )
        w.finish()
    return path


def _process(src: Path, out: Path, tmp_path: Path, **kw) -> None:
    calib = write_calib(tmp_path / "calib.txt")
    opts = ProcessOptions(
        input=str(src), output=str(out), calib={None: str(calib)}, device="cpu", **kw
    )
    assert run_process(opts, log=None).exit_code == EXIT_OK


def _decode_all(path: Path) -> list:
    """Every message through mcap's ROS 2 and protobuf decoder factories."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[Ros2DecoderFactory(), ProtobufDecoderFactory()])
        return list(reader.iter_decoded_messages())


def test_ros2_input_gives_a_ros2_bag_that_rosbags_reads(tmp_path: Path) -> None:
    src, out = _ros2_input(tmp_path / "in.mcap"), tmp_path / "out.mcap"
    _process(src, out, tmp_path, copy_input=True)
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
    assert {ch.message_encoding for ch in summary.channels.values()} == {"cdr"}
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert all("offered_qos_profiles" in ch.metadata for ch in summary.channels.values())
    with AnyReader([out]) as bag:
        types = {c.topic: c.msgtype for c in bag.connections}
        decoded = [(c.topic, t, bag.deserialize(raw, c.msgtype)) for c, t, raw in bag.messages()]
    assert types == {
        "/cam/image_raw": "sensor_msgs/msg/Image",
        "/cam/image_raw/keypoints": "spherefast_msgs/msg/Keypoints",
        "/cam/image_raw/annotations": "foxglove_msgs/msg/ImageAnnotations",
        "/cam2/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
        "/cam2/image_raw/compressed/keypoints": "spherefast_msgs/msg/Keypoints",
        "/cam2/image_raw/compressed/annotations": "foxglove_msgs/msg/ImageAnnotations",
        "/note": "std_msgs/msg/String",
    }
    assert len(decoded) == 3 * 7
    det = SphereFast(small_model(), device="cpu")
    kps = [m for topic, _, m in decoded if topic == "/cam/image_raw/keypoints"]
    imgs = frames(3)
    for i, msg in enumerate(kps):
        ref = det.detect(imgs[i])
        np.testing.assert_array_equal(msg.positions.reshape(-1, 2), ref.xy)
        np.testing.assert_array_equal(msg.scores, ref.scores)
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == T0 + i * PERIOD + 7
        assert (msg.header.frame_id, msg.height, msg.width) == ("cam", 48, 64)
    anns = [m for topic, _, m in decoded if topic == "/cam2/image_raw/compressed/annotations"]
    assert [a.points[0].timestamp.nanosec for a in anns] == [
        (T0 + i * PERIOD + 9) % 10**9 for i in range(3)
    ]
    # every message also decodes through mcap's own decoder factories
    generic = _decode_all(out)
    assert len(generic) == len(decoded)
    assert {m.schema.name for m in generic} == set(types.values())
    first = next(m.decoded_message for m in generic if m.channel.topic.endswith("raw/keypoints"))
    np.testing.assert_array_equal(np.asarray(first.scores, np.float32), kps[0].scores)


def test_input_publish_time_and_sequence_are_kept(tmp_path: Path) -> None:
    src, out = _ros2_input(tmp_path / "in.mcap"), tmp_path / "out.mcap"
    _process(src, out, tmp_path)
    got: dict[str, list] = {}
    with open(out, "rb") as fh:
        for _, ch, m in make_reader(fh).iter_messages():
            got.setdefault(ch.topic, []).append((m.log_time, m.publish_time, m.sequence))
    want = [(T0 + i * PERIOD, T0 + i * PERIOD - SKEW, 100 + i) for i in range(3)]
    assert got["/cam/image_raw/keypoints"] == want
    assert got["/cam/image_raw/annotations"] == want
    assert [s for *_, s in got["/cam2/image_raw/compressed/keypoints"]] == [200, 201, 202]


def test_foxglove_input_gives_protobuf_channels(tmp_path: Path) -> None:
    src, out = write_foxglove_pb(tmp_path / "in.mcap", frames(2)), tmp_path / "out.mcap"
    _process(src, out, tmp_path, copy_input=True)
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == ""
        summary = reader.get_summary()
    channels = {
        ch.topic: (ch.message_encoding, summary.schemas[ch.schema_id].name)
        for ch in summary.channels.values()
    }
    assert channels == {
        "/cam/image": ("protobuf", "foxglove.RawImage"),
        "/cam/image/keypoints": ("protobuf", "spherefast.v1.Keypoints"),
        "/cam/image/annotations": ("protobuf", "foxglove.ImageAnnotations"),
    }
    generic = _decode_all(out)
    assert len(generic) == 6
    kp = [m.decoded_message for m in generic if m.channel.topic == "/cam/image/keypoints"]
    ref = SphereFast(small_model(), device="cpu").detect(frames(2)[1])
    np.testing.assert_array_equal(np.array(kp[1].positions, np.float32).reshape(-1, 2), ref.xy)
    assert kp[1].timestamp.ToNanoseconds() == T0 + PERIOD + 7
    with pytest.raises(Exception, match="ros2"):  # not a ROS 2 bag: rosbags says why
        with AnyReader([out]) as bag:
            list(bag.messages())


def test_ros2_bag_leaves_out_copied_channels_that_are_not_cdr(tmp_path: Path) -> None:
    from mcap.records import Channel, Message, Schema

    rec = KeypointRecorder(tmp_path / "o.mcap", profile="ros2")
    schema = Schema(id=1, name="foxglove.Log", encoding="protobuf", data=b"")
    channel = Channel(id=1, topic="/log", message_encoding="protobuf", schema_id=1, metadata={})
    log = Message(channel_id=1, log_time=5, data=b"x", publish_time=5, sequence=0)
    assert rec.copy(schema, channel, log) is False
    ros = Schema(id=2, name="std_msgs/msg/String", encoding="ros2msg", data=b"string data\n")
    note = Channel(id=2, topic="/note", message_encoding="cdr", schema_id=2, metadata={})
    empty = b"\x00\x01\x00\x00\x01\x00\x00\x00\x00"  # CDR of String(data="")
    assert rec.copy(
        ros, note, Message(channel_id=2, log_time=6, data=empty, publish_time=6, sequence=0)
    )
    rec.close()
    assert rec.skipped_copies == {"/log": 1}
    with AnyReader([tmp_path / "o.mcap"]) as bag:
        (conn,) = bag.connections
        assert conn.topic == "/note" and conn.ext.offered_qos_profiles  # given a default
        ((c, _, raw),) = list(bag.messages())
        assert bag.deserialize(raw, c.msgtype).data == ""


# rosbag2 directories ---------------------------------------------------------------


def _rosbags_bag(path: Path, n: int) -> Path:
    """A real rosbag2 MCAP bag directory written by rosbags (metadata.yaml + .mcap)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    image = store.types["sensor_msgs/msg/Image"]
    header = store.types["std_msgs/msg/Header"]
    stamp = store.types["builtin_interfaces/msg/Time"]
    with BagWriter(path, version=9, storage_plugin=StoragePlugin.MCAP) as bag:
        conn = bag.add_connection("/cam/image_raw", "sensor_msgs/msg/Image", typestore=store)
        for i, img in enumerate(frames(n)):
            t = T0 + i * PERIOD
            msg = image(
                header=header(stamp=stamp(sec=t // 10**9, nanosec=t % 10**9), frame_id="cam"),
                height=48,
                width=64,
                encoding="mono8",
                is_bigendian=0,
                step=64,
                data=img.ravel(),
            )
            bag.write(conn, t, store.serialize_cdr(msg, "sensor_msgs/msg/Image"))
    return path


def test_rosbag2_directory_reads_as_one_input(tmp_path: Path) -> None:
    bag = _rosbags_bag(tmp_path / "bag", 3)
    files = bag_files(bag)
    assert len(files) == 1 and files[0].endswith(".mcap")
    assert input_profile(bag) == "ros2"
    reader = BagReader(bag)
    imgs = [m for m in reader if isinstance(m, ImageMessage)]
    assert [m.skip_reason for m in imgs] == [None] * 3
    np.testing.assert_array_equal(imgs[2].image, frames(3)[2])
    assert reader.report.complete and reader.report.messages == 3
    ((topic, count),) = [(t.topic, t.message_count) for t in image_topics(bag) or []]
    assert (topic, count) == ("/cam/image_raw", 3)


def test_split_bag_is_read_file_after_file(tmp_path: Path) -> None:
    """A bag split in two (``ros2 bag record --max-bag-size``): both files, in listed order."""
    first = _rosbags_bag(tmp_path / "a", 2)
    second = _rosbags_bag(tmp_path / "b", 3)
    bag = tmp_path / "split"
    bag.mkdir()
    (bag / "split_0.mcap").write_bytes(Path(bag_files(first)[0]).read_bytes())
    (bag / "split_1.mcap").write_bytes(Path(bag_files(second)[0]).read_bytes())
    yaml = YAML(typ="safe")
    meta = yaml.load((first / "metadata.yaml").read_text())
    meta["rosbag2_bagfile_information"]["relative_file_paths"] = ["split_1.mcap", "split_0.mcap"]
    with open(bag / "metadata.yaml", "w") as fh:
        yaml.dump(meta, fh)
    reader = BagReader(bag)
    got = [m.log_time_ns for m in reader if isinstance(m, ImageMessage)]
    assert got == [T0 + i * PERIOD for i in (0, 1, 2, 0, 1)]  # split_1 (3 frames) first
    assert reader.report.messages == 5 and reader.report.complete
    assert image_topics(bag)[0].message_count == 5  # type: ignore[index]


def test_damaged_file_of_a_bag_is_named_and_the_next_is_read(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    good = Path(bag_files(_rosbags_bag(tmp_path / "g", 2))[0]).read_bytes()
    (bag / "x_0.mcap").write_bytes(good[: len(good) // 2])  # cut short, no metadata.yaml
    (bag / "x_1.mcap").write_bytes(good)
    reader = BagReader(bag)
    got = [m for m in reader if isinstance(m, ImageMessage)]
    assert len(got) >= 2 and not reader.report.complete
    assert reader.report.error is not None and reader.report.error.startswith("x_0.mcap")


@pytest.mark.parametrize(
    ("storage", "files", "match"),
    [
        ("sqlite3", ["b_0.db3"], "is a sqlite3 bag; convert it"),
        ("mcap", [], "lists no files"),
    ],
)
def test_bags_that_cannot_be_read_are_refused(
    tmp_path: Path, storage: str, files: list, match: str
) -> None:
    meta = {
        "rosbag2_bagfile_information": {
            "version": 5,
            "storage_identifier": storage,
            "relative_file_paths": files,
        }
    }
    with open(tmp_path / "metadata.yaml", "w") as fh:
        YAML(typ="safe").dump(meta, fh)
    with pytest.raises(McapInputError, match=match):
        BagReader(tmp_path)


def test_folder_without_bag_files_is_refused(tmp_path: Path) -> None:
    with pytest.raises(McapInputError, match="neither metadata.yaml nor .mcap files"):
        bag_files(tmp_path)
