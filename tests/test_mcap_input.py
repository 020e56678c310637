"""Reading images out of MCAP files: every message kind, topic discovery, damaged files."""

from __future__ import annotations

import base64
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from test_mcap_fixtures import (
    KINDS,
    PERIOD,
    SIZE_HW,
    T0,
    frames,
    write_foxglove_json,
    write_kind,
    write_ros2,
)

from spherefast_service.codec import ImageDecodeError, decode_compressed_image, decode_raw_image
from spherefast_service.mcap_input import (
    ImageMessage,
    McapImageReader,
    McapInputError,
    RawMessage,
    summary_image_topics,
)
from spherefast_service.ros_images import foxglove_json_to_array

# Pixel conversions ---------------------------------------------------------------------


def test_raw_encodings_convert_to_mono_or_bgr() -> None:
    rng = np.random.default_rng(1)
    bgr = rng.integers(0, 256, (3, 4, 3), dtype=np.uint8)
    kw = {"width": 4, "height": 3}
    np.testing.assert_array_equal(decode_raw_image(bgr.tobytes(), encoding="bgr8", **kw), bgr)
    rgb = bgr[:, :, ::-1].tobytes()
    np.testing.assert_array_equal(decode_raw_image(rgb, encoding="rgb8", **kw), bgr)
    rgba = np.concatenate([bgr[:, :, ::-1], np.full((3, 4, 1), 9, np.uint8)], axis=2)
    np.testing.assert_array_equal(decode_raw_image(rgba.tobytes(), encoding="rgba8", **kw), bgr)
    bgra = np.concatenate([bgr, np.full((3, 4, 1), 9, np.uint8)], axis=2)
    np.testing.assert_array_equal(decode_raw_image(bgra.tobytes(), encoding="bgra8", **kw), bgr)
    mono = bgr[:, :, 0]
    padded = np.zeros((3, 6), np.uint8)
    padded[:, :4] = mono
    got = decode_raw_image(padded.tobytes(), encoding="mono8", step=6, **kw)
    np.testing.assert_array_equal(got, mono)


@pytest.mark.parametrize("bigendian", [False, True])
def test_mono16_is_scaled_to_8_bits(bigendian: bool) -> None:
    v = np.array([[0, 255, 256, 65535]], dtype=">u2" if bigendian else "<u2")
    got = decode_raw_image(
        v.tobytes(), width=4, height=1, encoding="mono16", is_bigendian=bigendian
    )
    assert got.tolist() == [[0, 0, 1, 255]]


def test_unknown_encoding_and_short_data_are_typed_errors() -> None:
    with pytest.raises(ImageDecodeError, match="raw encoding 'nv21' is not one of") as exc:
        decode_raw_image(b"\0" * 16, width=4, height=2, encoding="nv21")
    assert exc.value.reason == "unknown-encoding"
    with pytest.raises(ImageDecodeError, match="data is 7 bytes but mono8 4x2 .* needs 8") as exc:
        decode_raw_image(b"\0" * 7, width=4, height=2, encoding="mono8")
    assert exc.value.reason == "bad-size"


def test_compressed_png_jpeg_and_16_bit() -> None:
    img = frames(1)[0]
    ok, png = cv2.imencode(".png", img)
    np.testing.assert_array_equal(
        decode_compressed_image(png.tobytes(), "mono8; png compressed")[0], img
    )
    ok, png16 = cv2.imencode(".png", img.astype(np.uint16) * 256)
    np.testing.assert_array_equal(decode_compressed_image(png16.tobytes(), "png")[0], img)
    color = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    ok, jpg = cv2.imencode(".jpg", color, [cv2.IMWRITE_JPEG_QUALITY, 98])
    got = decode_compressed_image(jpg.tobytes(), "bgr8; jpeg compressed bgr8")[0]
    assert got.shape == (*SIZE_HW, 3)
    assert np.abs(got.astype(int) - color).mean() < 2.0


@pytest.mark.parametrize(
    ("data", "fmt", "reason"),
    [
        (b"\xff\xd8 not really a jpeg", "jpeg", "undecodable"),
        (b"", "png", "undecodable"),
        (b"\0" * 20, "16UC1; compressedDepth png", "unknown-format"),
        (b"\0" * 20, "h264", "unknown-format"),
    ],
)
def test_bad_compressed_images_have_reasons(data: bytes, fmt: str, reason: str) -> None:
    with pytest.raises(ImageDecodeError) as exc:
        decode_compressed_image(data, fmt)[0]
    assert exc.value.reason == reason


def test_foxglove_json_fields_and_errors() -> None:
    img = frames(1)[0]
    obj = {
        "timestamp": {"sec": 3, "nsec": 5},
        "frame_id": "f",
        "width": 64,
        "height": 48,
        "encoding": "mono8",
        "step": 64,
        "data": base64.b64encode(img.tobytes()).decode(),
    }
    got, stamp, fid, compressed = foxglove_json_to_array(obj, "foxglove.RawImage")
    assert compressed is None
    np.testing.assert_array_equal(got, img)
    assert (stamp, fid) == (3_000_000_005, "f")
    with pytest.raises(ImageDecodeError, match="malformed foxglove.RawImage") as exc:
        foxglove_json_to_array({**obj, "data": "***"}, "foxglove.RawImage")
    assert exc.value.reason == "bad-message"


# Reading files ----------------------------------------------------------------------


def _images(path: Path, **kw) -> tuple[list[ImageMessage], McapImageReader]:
    reader = McapImageReader(path, **kw)
    return [m for m in reader if isinstance(m, ImageMessage)], reader


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_round_trips(tmp_path: Path, kind: str) -> None:
    imgs = frames(3)
    msgs, reader = _images(write_kind(kind, tmp_path / f"{kind}.mcap", imgs))
    assert [m.skip_reason for m in msgs] == [None] * 3
    for i, (m, img) in enumerate(zip(msgs, imgs, strict=True)):
        np.testing.assert_array_equal(m.image, img)
        assert (m.log_time_ns, m.stamp_ns, m.frame_id) == (
            T0 + i * PERIOD,
            T0 + i * PERIOD + 7,
            "cam",
        )
    assert reader.report.complete and reader.report.messages == 3


def test_reads_a_bag_written_by_rosbags(tmp_path: Path) -> None:
    """rosbags (PyPI) writes real rosbag2 MCAP files, independently of mcap-ros2-support."""
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as BagWriter
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image, Compressed = (
        ts.types["sensor_msgs/msg/Image"],
        ts.types["sensor_msgs/msg/CompressedImage"],
    )
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    imgs = frames(2)
    with BagWriter(tmp_path / "bag", version=8, storage_plugin=StoragePlugin.MCAP) as bag:
        raw = bag.add_connection("/cam/image_raw", Image.__msgtype__, typestore=ts)
        comp = bag.add_connection("/cam/image_raw/compressed", Compressed.__msgtype__, typestore=ts)
        for i, img in enumerate(imgs):
            hdr = Header(stamp=Time(sec=100 + i, nanosec=5), frame_id="cam")
            msg = Image(
                header=hdr,
                height=48,
                width=64,
                encoding="mono8",
                is_bigendian=0,
                step=64,
                data=img.ravel(),
            )
            bag.write(raw, T0 + i, ts.serialize_cdr(msg, Image.__msgtype__))
            png = np.frombuffer(cv2.imencode(".png", img)[1].tobytes(), np.uint8)
            cmsg = Compressed(header=hdr, format="png", data=png)
            bag.write(comp, T0 + i, ts.serialize_cdr(cmsg, Compressed.__msgtype__))
    (path,) = (tmp_path / "bag").glob("*.mcap")
    topics = summary_image_topics(path)
    assert [(t.topic, t.schema_name, t.message_count) for t in topics] == [
        ("/cam/image_raw", "sensor_msgs/msg/Image", 2),
        ("/cam/image_raw/compressed", "sensor_msgs/msg/CompressedImage", 2),
    ]
    msgs, _ = _images(path)
    assert len(msgs) == 4
    for m in msgs:
        np.testing.assert_array_equal(m.image, imgs[m.stamp_ns // 10**9 - 100])
        assert m.frame_id == "cam"


def test_topic_selection_and_raw_passthrough(tmp_path: Path) -> None:
    path = tmp_path / "mixed.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        other = w.register_channel("/tf", "json", 0)
        w.add_message(other, T0, b'{"x": 1}', T0)
        w.finish()
    assert summary_image_topics(path) == []
    items = list(McapImageReader(path, include_raw=True))
    assert len(items) == 1 and isinstance(items[0], RawMessage)
    assert items[0].record.data == b'{"x": 1}' and items[0].channel.topic == "/tf"
    ros = write_ros2(tmp_path / "r.mcap", frames(2))
    msgs, reader = _images(ros, topics=["/other"])
    assert msgs == [] and reader.report.messages == 2


def test_not_an_mcap_file(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"hello, not an mcap")
    with pytest.raises(McapInputError, match="is not an MCAP file"):
        McapImageReader(bad)
    with pytest.raises(McapInputError, match="cannot read"):
        McapImageReader(tmp_path / "missing.mcap")


def test_undecodable_messages_are_skipped_with_reasons(tmp_path: Path) -> None:
    path = write_foxglove_json(
        tmp_path / "j.mcap",
        frames(1),
        compressed=True,
        extra=[b"not json", b'{"format": "png", "data": "AAAA"}'],
    )
    msgs, _ = _images(path)
    assert [m.skip_reason for m in msgs] == [None, "bad-message", "undecodable"]


# Damaged files ----------------------------------------------------------------------


def _small_chunks(tmp_path: Path, n: int = 6) -> Path:
    # ~3 KB frames and 1 KB chunks: one message per chunk, so cuts fall between messages.
    return write_ros2(tmp_path / "in.mcap", frames(n), chunk_size=1024)


@pytest.mark.parametrize("keep", [0.3, 0.6, 0.95])
def test_truncated_file_yields_every_complete_chunk(tmp_path: Path, keep: float) -> None:
    src = _small_chunks(tmp_path)
    data = src.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    assert summary_image_topics(cut) is None
    msgs, reader = _images(cut)
    full, _ = _images(src)
    assert 0 < len(msgs) < 6 or keep > 0.9
    for m, ref in zip(msgs, full, strict=False):
        np.testing.assert_array_equal(m.image, ref.image)
    assert not reader.report.complete
    assert 0 < reader.report.stopped_at <= len(data) * keep
    assert "ends early at byte" in reader.report.describe()


def test_unfinished_file_is_fully_recovered(tmp_path: Path) -> None:
    path = tmp_path / "unfinished.mcap"
    fh = open(path, "wb")  # noqa: SIM115 -- left open on purpose, like a crashed recorder
    w = Writer(fh, chunk_size=1024)
    w.start()
    sid = w.register_schema("foxglove.RawImage", "jsonschema", b"{}")
    cid = w.register_channel("/cam", "json", sid)
    for i, img in enumerate(frames(3)):
        obj = (
            f'{{"width": 64, "height": 48, "encoding": "mono8", "step": 64, '
            f'"data": "{base64.b64encode(img.tobytes()).decode()}"}}'
        )
        w.add_message(cid, T0 + i, obj.encode(), T0 + i)
    w.flush()
    fh.close()
    msgs, reader = _images(path)
    assert len(msgs) == 3 and not reader.report.complete
    assert reader.report.error == "end of file inside a record"


def test_corrupt_chunk_is_skipped_and_reading_goes_on(tmp_path: Path) -> None:
    src = _small_chunks(tmp_path)
    with open(src, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) == 6
    data = bytearray(src.read_bytes())
    # Chunk record: opcode, length, 3 x u64 times/size, u32 crc, "zstd" string, u64 length,
    # then the compressed bytes: flip one of those in the third chunk.
    data[chunks[2].chunk_start_offset + 1 + 8 + 24 + 4 + 8 + 8 + 10] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    msgs, reader = _images(bad)
    assert len(msgs) == 5
    assert [m.log_time_ns for m in msgs] == [T0 + i * PERIOD for i in (0, 1, 3, 4, 5)]
    assert len(reader.report.skipped_chunks) == 1
    assert reader.report.complete
    assert "1 damaged chunk(s) skipped" in reader.report.describe()
