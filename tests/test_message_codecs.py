"""The message codecs against independent implementations, both ways.

CDR: rosbags' typestore (its own serialiser and deserialiser, given the committed .msg
definitions) and mcap-ros2-support's decoder (given the ros2msg schema text). Protobuf: the
classes protoc generated from the committed .proto and foxglove-schemas-protobuf's.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from spherefast_service.codec import CodecError, decode_keypoints, encode_keypoints
from spherefast_service.codec.cdr import CdrError, CdrReader, CdrWriter
from spherefast_service.codec.messages import (
    RosCompressedImage,
    RosImage,
    annotations_proto,
    decode_compressed_image_cdr,
    decode_image_cdr,
    decode_keypoints_cdr,
    decode_keypoints_proto,
    encode_annotations_cdr,
    encode_compressed_image_cdr,
    encode_image_cdr,
    encode_keypoints_cdr,
    encode_keypoints_proto,
    keypoints_message,
)
from spherefast_service.msgs import (
    ANNOTATIONS_TYPE,
    COMPRESSED_IMAGE_TYPE,
    IMAGE_TYPE,
    KEYPOINTS_TYPE,
    dependencies,
    load,
    ros2msg_schema,
)
from spherefast_service.msgs.keypoints_pb2 import Keypoints as KeypointsProto

STAMP = 1_700_000_000_123_456_789
SETTINGS = {"ring": "circle", "threshold": 20, "n": 9}


def _kps(n: int, seed: int = 0) -> SimpleNamespace:
    rng = np.random.default_rng(seed)
    b = rng.normal(size=(n, 3))
    return SimpleNamespace(
        xy=rng.uniform(0, 640, (n, 2)).astype(np.float32),
        bearings=(b / np.linalg.norm(b, axis=1, keepdims=True)).astype(np.float32),
        scores=rng.uniform(1, 90, n).astype(np.float32),
        truncated=n > 3,
        image_size_hw=(480, 640),
    )


def _message(n: int = 7, seed: int = 0):
    return keypoints_message(
        _kps(n, seed),
        frame_id="cam_optical",
        sequence=2**40 + n,
        stamp_ns=STAMP,
        settings=SETTINGS,
        timing={"detect_s": 0.25, "total_s": 0.5},
    )


@pytest.fixture(scope="module")
def store():
    ts = get_typestore(Stores.ROS2_JAZZY)
    for top in (KEYPOINTS_TYPE, ANNOTATIONS_TYPE):
        for name in (top, *dependencies(top)):
            if name not in ts.types:
                ts.register(get_types_from_msg(load(name).text, name))
    return ts


def _mcap_decoder(type_name: str):
    schema = Schema(
        id=1, name=type_name, encoding="ros2msg", data=ros2msg_schema(type_name).encode()
    )
    return DecoderFactory().decoder_for("cdr", schema)


def _assert_same(got, want) -> None:
    np.testing.assert_array_equal(got.xy, want.xy)
    np.testing.assert_array_equal(got.bearings, want.bearings)
    np.testing.assert_array_equal(got.scores, want.scores)
    assert (
        got.truncated,
        got.image_size_hw,
        got.frame_id,
        got.sequence,
        got.stamp_ns,
        got.settings,
        got.timing,
    ) == (
        want.truncated,
        want.image_size_hw,
        want.frame_id,
        want.sequence,
        want.stamp_ns,
        want.settings,
        want.timing,
    )


@pytest.mark.parametrize("n", [0, 1, 7, 500])
def test_keypoints_cdr_reads_as_rosbags_and_mcap_read_it(store, n: int) -> None:
    msg = _message(n)
    data = encode_keypoints_cdr(msg)
    for ros in (store.deserialize_cdr(data, KEYPOINTS_TYPE), _mcap_decoder(KEYPOINTS_TYPE)(data)):
        assert (ros.header.stamp.sec, ros.header.stamp.nanosec) == divmod(STAMP, 10**9)
        assert (ros.header.frame_id, ros.height, ros.width) == ("cam_optical", 480, 640)
        assert (ros.sequence, bool(ros.truncated)) == (msg.sequence, msg.truncated)
        np.testing.assert_array_equal(np.asarray(ros.positions, np.float32), msg.xy.ravel())
        np.testing.assert_array_equal(np.asarray(ros.bearings, np.float32), msg.bearings.ravel())
        np.testing.assert_array_equal(np.asarray(ros.scores, np.float32), msg.scores)
        assert ros.settings == '{"n": 9, "ring": "circle", "threshold": 20}'
        assert (ros.queue_s, ros.detect_s, ros.total_s) == (0.0, 0.25, 0.5)
    # rosbags' own serialisation of what it read is byte for byte ours, and we read it back
    again = store.serialize_cdr(store.deserialize_cdr(data, KEYPOINTS_TYPE), KEYPOINTS_TYPE)
    assert bytes(again) == data
    _assert_same(decode_keypoints_cdr(again), msg)


def test_keypoints_proto_reads_as_the_generated_class_reads_it() -> None:
    msg = _message(9)
    pb = KeypointsProto.FromString(encode_keypoints_proto(msg))
    assert (
        pb.timestamp.ToNanoseconds(),
        pb.frame_id,
        pb.height,
        pb.width,
        pb.sequence,
        pb.truncated,
    ) == (STAMP, "cam_optical", 480, 640, msg.sequence, True)
    np.testing.assert_array_equal(np.array(pb.positions, np.float32), msg.xy.ravel())
    np.testing.assert_array_equal(np.array(pb.bearings, np.float32), msg.bearings.ravel())
    np.testing.assert_array_equal(np.array(pb.scores, np.float32), msg.scores)
    assert (pb.detect_s, pb.total_s) == (0.25, 0.5)
    # the generated class's own serialisation decodes to the same value
    _assert_same(decode_keypoints_proto(pb.SerializeToString()), msg)


def test_every_encoding_of_one_detection_decodes_to_the_same_value() -> None:
    kps = _kps(11, seed=3)
    kps.angles = np.linspace(-3, 3, 11, dtype=np.float32)
    kps.descriptors, kps.descriptor = np.full((11, 32), 7, np.uint8), "orb"
    msg = keypoints_message(kps, frame_id="f", sequence=5, stamp_ns=STAMP, settings=SETTINGS)
    cdr = decode_keypoints(*encode_keypoints(msg, "application/cdr"))
    _assert_same(cdr, msg)
    _assert_same(decode_keypoints(*encode_keypoints(msg, "application/protobuf")), msg)
    _assert_same(decode_keypoints_cdr(encode_keypoints_cdr(msg)), cdr)
    _assert_same(decode_keypoints_proto(encode_keypoints_proto(msg)), cdr)
    np.testing.assert_array_equal(cdr.angles, kps.angles)
    np.testing.assert_array_equal(cdr.descriptors, kps.descriptors)
    assert (cdr.scales.size, cdr.descriptor) == (0, "orb")


@pytest.mark.parametrize("n", [0, 3])
def test_annotations_cdr_read_by_rosbags_and_mcap(store, n: int) -> None:
    xy = _kps(n).xy
    data = encode_annotations_cdr(xy, STAMP)
    for ros in (
        store.deserialize_cdr(data, ANNOTATIONS_TYPE),
        _mcap_decoder(ANNOTATIONS_TYPE)(data),
    ):
        assert (len(ros.circles), len(ros.points), len(ros.texts)) == (0, 1, 0)
        pts = ros.points[0]
        assert (pts.timestamp.sec, pts.timestamp.nanosec) == divmod(STAMP, 10**9)
        assert pts.type == 1 and pts.thickness == 4.0
        np.testing.assert_allclose(
            [(p.x, p.y) for p in pts.points] or np.zeros((0, 2)), xy.astype(np.float64) + 0.5
        )
        oc = pts.outline_color
        assert (oc.r, oc.g, oc.b, oc.a) == (0.1, 1.0, 0.2, 1.0)
    assert (
        bytes(store.serialize_cdr(store.deserialize_cdr(data, ANNOTATIONS_TYPE), ANNOTATIONS_TYPE))
        == data
    )


def test_annotations_proto_match_the_cdr_ones() -> None:
    xy = _kps(4).xy
    pb = ImageAnnotations.FromString(annotations_proto(xy, STAMP).SerializeToString())
    np.testing.assert_allclose([(p.x, p.y) for p in pb.points[0].points], xy + 0.5, rtol=1e-7)
    assert pb.points[0].timestamp.ToNanoseconds() == STAMP


def test_images_cdr_both_ways(store) -> None:
    pixels = np.arange(12, dtype=np.uint8).tobytes()
    img = RosImage(STAMP, "cam", 2, 3, "rgb8", False, 6, pixels)
    ros = store.deserialize_cdr(encode_image_cdr(img), IMAGE_TYPE)
    assert (ros.height, ros.width, ros.encoding, ros.step, ros.data.tobytes()) == (
        2,
        3,
        "rgb8",
        6,
        pixels,
    )
    back = decode_image_cdr(store.serialize_cdr(ros, IMAGE_TYPE))
    assert (back.stamp_ns, back.frame_id, back.encoding, bytes(back.data)) == (
        STAMP,
        "cam",
        "rgb8",
        pixels,
    )
    comp = RosCompressedImage(STAMP, "cam", "jpeg", b"\xff\xd8jpeg")
    ros = store.deserialize_cdr(encode_compressed_image_cdr(comp), COMPRESSED_IMAGE_TYPE)
    assert (ros.format, ros.data.tobytes()) == ("jpeg", b"\xff\xd8jpeg")
    back = decode_compressed_image_cdr(store.serialize_cdr(ros, COMPRESSED_IMAGE_TYPE))
    assert (back.format, bytes(back.data), back.stamp_ns) == ("jpeg", b"\xff\xd8jpeg", STAMP)


def test_cdr_alignment_counts_from_the_end_of_the_header() -> None:
    w = CdrWriter()
    w.uint8(1)
    w.float64(2.0)  # 7 bytes of padding: offset 8 after the 4-byte header
    w.string("")
    data = w.getvalue()
    assert len(data) == 4 + 8 + 8 + 4 + 1
    r = CdrReader(data)
    assert (r.uint8(), r.float64(), r.string()) == (1, 2.0, "")


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"\x00\x01", "shorter than its header"),
        (b"\x00\x00\x00\x00" + bytes(16), "not CDR little-endian"),
        (b"\x00\x01\x00\x00\x05\x00\x00\x00ab", "string needs 5 bytes"),
        (b"\x00\x01\x00\x00\x02\x00\x00\x00ab", "not NUL-terminated"),
    ],
)
def test_cdr_reader_refuses_bad_bytes(data: bytes, match: str) -> None:
    with pytest.raises(CdrError, match=match):
        CdrReader(data).string()


def test_truncated_keypoints_are_a_codec_error() -> None:
    data = encode_keypoints_cdr(_message(5))
    with pytest.raises(CodecError, match="bad_keypoints: spherefast_msgs/msg/Keypoints"):
        decode_keypoints_cdr(data[: len(data) // 2])


def test_huge_claimed_count_is_refused_before_allocating() -> None:
    w = CdrWriter()
    w.header(0, "")
    w.uint32(1)
    w.uint32(1)
    w.uint64(0)
    w.boolean(False)
    w.uint32(0xFFFFFFFF)  # positions count: 16 GiB claimed
    with pytest.raises(CodecError, match="4294967295 x float32"):
        decode_keypoints_cdr(w.getvalue())


def test_inconsistent_arrays_are_refused() -> None:
    pb = KeypointsProto(positions=[1.0, 2.0, 3.0], scores=[1.0])
    with pytest.raises(CodecError, match="3 position values and 0 bearing values for 1 scores"):
        decode_keypoints_proto(pb.SerializeToString())


def test_settings_that_are_not_json_are_refused() -> None:
    with pytest.raises(CodecError, match="settings are not JSON"):
        decode_keypoints_proto(KeypointsProto(settings="{nope").SerializeToString())


def test_bytes_that_are_not_protobuf_are_refused() -> None:
    with pytest.raises(CodecError, match="bad_keypoints: spherefast.v1.Keypoints"):
        decode_keypoints_proto(b"\xff\xff\xff")


def test_mismatched_detector_output_is_refused() -> None:
    kps = _kps(3)
    kps.scores = kps.scores[:2]
    with pytest.raises(CodecError, match="3 pixels, 3 bearings and 2 scores differ"):
        keypoints_message(kps)
    with pytest.raises(CodecError, match="unknown timing keys"):
        keypoints_message(_kps(1), timing={"wall_s": 1.0})


def test_bad_image_bytes_are_a_frame_error() -> None:
    with pytest.raises(CodecError, match="bad_frame: sensor_msgs/msg/Image"):
        decode_image_cdr(b"\x00\x01\x00\x00\x01")
    with pytest.raises(CodecError, match="bad_frame: sensor_msgs/msg/CompressedImage"):
        decode_compressed_image_cdr(b"\x00\x01\x00\x00")
