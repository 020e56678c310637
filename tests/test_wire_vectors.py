"""The committed golden wire vectors (tests/golden/wire/, made by tools/make_wire_vectors.py).

Each file is decoded by this project's decoders and by independent ones (rosbags for CDR,
the protoc-generated and Foxglove classes for protobuf, zenoh-ext for the attachments) and
compared with the values vectors.json states; messages built by those independent encoders
from the same values are read by this project's decoders (CDR: byte for byte the vector);
today's encoders must still write the committed bytes, so that a wire change is always a
deliberate one. ``keypoints_v1.0.*`` are the vectors of the message before its version 1.1
fields: a reader of 1.1 must still read them (and a 1.0 reader skips the 1.1 fields).
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zenoh
import zenoh.ext as ze
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from spherefast_service.codec import WireAttachment, decode_frame, decode_keypoints
from spherefast_service.codec.messages import (
    decode_image_cdr,
    decode_keypoints_cdr,
    decode_keypoints_proto,
)
from spherefast_service.msgs import ANNOTATIONS_TYPE, KEYPOINTS_TYPE, dependencies, load
from spherefast_service.msgs.keypoints_pb2 import Keypoints as KeypointsProto
from spherefast_service.ros2_zenoh import Attachment

REPO = Path(__file__).resolve().parents[1]
WIRE = REPO / "tests" / "golden" / "wire"
INDEX = json.loads((WIRE / "vectors.json").read_text())


def _bytes(name: str) -> bytes:
    return (WIRE / name).read_bytes()


@pytest.fixture(scope="module")
def store():
    ts = get_typestore(Stores.ROS2_JAZZY)
    for top in (KEYPOINTS_TYPE, ANNOTATIONS_TYPE):
        for name in (top, *dependencies(top)):
            if name not in ts.types:
                ts.register(get_types_from_msg(load(name).text, name))
    return ts


def _f32(values) -> np.ndarray:
    return np.asarray(values, np.float32)


def _check_keypoints(got, want: dict, *, features: bool = True) -> None:
    if features:
        np.testing.assert_array_equal(got.scales, _f32(want["scales"]))
        np.testing.assert_array_equal(got.angles, _f32(want["angles"]))
        np.testing.assert_array_equal(got.descriptors, np.array(want["descriptors"], np.uint8))
        assert got.descriptor == want["descriptor"]
    else:  # a version 1.0 message: no features
        assert (got.scales.size, got.angles.size, got.descriptors.size) == (0, 0, 0)
    np.testing.assert_array_equal(got.xy, _f32(want["positions"]))
    np.testing.assert_array_equal(got.bearings, _f32(want["bearings"]))
    np.testing.assert_array_equal(got.scores, _f32(want["scores"]))
    assert (
        got.stamp_ns,
        got.frame_id,
        got.image_size_hw,
        got.sequence,
        got.truncated,
        got.settings,
    ) == (
        want["stamp_ns"],
        want["frame_id"],
        (want["height"], want["width"]),
        want["sequence"],
        want["truncated"],
        want["settings"],
    )


@pytest.mark.parametrize("name", sorted(INDEX))
def test_vector_matches_its_index_entry(name: str) -> None:
    data = _bytes(name)
    assert (len(data), hashlib.sha256(data).hexdigest()) == (
        INDEX[name]["size"],
        INDEX[name]["sha256"],
    )


def test_encoders_still_write_the_committed_bytes() -> None:
    done = subprocess.run(
        [sys.executable, "tools/make_wire_vectors.py", "--check"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr


def test_keypoints_cdr(store) -> None:
    want = INDEX["keypoints.cdr"]["values"]
    _check_keypoints(decode_keypoints_cdr(_bytes("keypoints.cdr")), want)
    ros = store.deserialize_cdr(_bytes("keypoints.cdr"), KEYPOINTS_TYPE)
    np.testing.assert_array_equal(ros.positions, _f32(want["positions"]).ravel())
    assert json.loads(ros.settings) == want["settings"]
    assert ros.detect_s == np.float32(want["timing"]["detect_s"])
    assert INDEX["keypoints.cdr"]["type_hash"] == store.hash_rihs01(KEYPOINTS_TYPE)


def test_keypoints_protobuf() -> None:
    want = INDEX["keypoints.pb"]["values"]
    _check_keypoints(decode_keypoints_proto(_bytes("keypoints.pb")), want)
    pb = KeypointsProto.FromString(_bytes("keypoints.pb"))
    np.testing.assert_array_equal(_f32(pb.bearings), _f32(want["bearings"]).ravel())
    assert (pb.timestamp.ToNanoseconds(), pb.frame_id) == (want["stamp_ns"], want["frame_id"])


def _values_message(store, want: dict):
    """A ``spherefast_msgs/msg/Keypoints`` built with rosbags' classes from ``want``."""
    Keypoints, Header, Time = (
        store.types[t]
        for t in (KEYPOINTS_TYPE, "std_msgs/msg/Header", "builtin_interfaces/msg/Time")
    )
    sec, nsec = divmod(want["stamp_ns"], 10**9)
    return Keypoints(
        header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=want["frame_id"]),
        height=want["height"],
        width=want["width"],
        sequence=want["sequence"],
        truncated=want["truncated"],
        positions=_f32(want["positions"]).ravel(),
        bearings=_f32(want["bearings"]).ravel(),
        scores=_f32(want["scores"]),
        settings=json.dumps(want["settings"], sort_keys=True),
        **{k: np.float32(v) for k, v in want["timing"].items()},
        scales=_f32(want["scales"]),
        angles=_f32(want["angles"]),
        descriptors=np.array(want["descriptors"], np.uint8).ravel(),
        descriptor=want["descriptor"],
    )


def test_keypoints_from_independent_encoders(store) -> None:
    """rosbags' CDR serializer and the protobuf runtime, fed vectors.json's values: our
    decoders read their bytes (rosbags writes exactly the committed vector)."""
    want = INDEX["keypoints.cdr"]["values"]
    cdr = bytes(store.serialize_cdr(_values_message(store, want), KEYPOINTS_TYPE))
    assert cdr == _bytes("keypoints.cdr")
    _check_keypoints(decode_keypoints(cdr, INDEX["keypoints.cdr"]["zenoh_encoding"]), want)
    pb = KeypointsProto(
        frame_id=want["frame_id"],
        height=want["height"],
        width=want["width"],
        sequence=want["sequence"],
        truncated=want["truncated"],
        positions=_f32(want["positions"]).ravel().tolist(),
        bearings=_f32(want["bearings"]).ravel().tolist(),
        scores=want["scores"],
        settings=json.dumps(want["settings"]),
        scales=want["scales"],
        angles=want["angles"],
        descriptors=np.array(want["descriptors"], np.uint8).tobytes(),
        descriptor=want["descriptor"],
        **want["timing"],
    )
    pb.timestamp.FromNanoseconds(want["stamp_ns"])
    got = decode_keypoints(pb.SerializeToString(), INDEX["keypoints.pb"]["zenoh_encoding"])
    _check_keypoints(got, want)


def test_version_1_0_keypoints_are_still_read(store) -> None:
    """Readers of 1.1 read 1.0 messages (the fields it added come out empty)."""
    want = INDEX["keypoints.cdr"]["values"]
    _check_keypoints(decode_keypoints_cdr(_bytes("keypoints_v1.0.cdr")), want, features=False)
    _check_keypoints(decode_keypoints_proto(_bytes("keypoints_v1.0.pb")), want, features=False)


def test_a_later_minor_version_is_read_by_this_one() -> None:
    """A v1.2 message appends fields: CDR bytes after ``descriptor`` and an unknown protobuf
    field are ignored, so this build reads the message it knows."""
    want = INDEX["keypoints.cdr"]["values"]
    later_cdr = _bytes("keypoints.cdr") + bytes(3) + (7).to_bytes(4, "little") + b"abcdef\0"
    _check_keypoints(decode_keypoints_cdr(later_cdr), want)
    later_pb = _bytes("keypoints.pb") + b"\xfa\x06\x03abc"
    _check_keypoints(decode_keypoints_proto(later_pb), want)  # field 111 (bytes) "abc"


def test_annotations_cdr_and_protobuf(store) -> None:
    want = INDEX["annotations.cdr"]["values"]
    assert INDEX["annotations.pb"]["values"] == want
    ros = store.deserialize_cdr(_bytes("annotations.cdr"), ANNOTATIONS_TYPE).points[0]
    pb = ImageAnnotations.FromString(_bytes("annotations.pb")).points[0]
    for points, stamp in (
        (ros.points, ros.timestamp.sec * 10**9 + ros.timestamp.nanosec),
        (pb.points, pb.timestamp.ToNanoseconds()),
    ):
        assert [[p.x, p.y] for p in points] == want["points"]
        assert stamp == want["timestamp_ns"]
    assert (ros.type, pb.type, ros.thickness, pb.thickness) == (1, 1, 4.0, 4.0)
    oc = ros.outline_color
    assert [oc.r, oc.g, oc.b, oc.a] == want["outline_color"]


def test_image_cdr_and_frame(store) -> None:
    want = INDEX["image_mono8.cdr"]["values"]
    pixels = np.array(want["data"], np.uint8).reshape(want["height"], want["width"])
    ros = store.deserialize_cdr(_bytes("image_mono8.cdr"), "sensor_msgs/msg/Image")
    assert (ros.encoding, ros.step, ros.header.frame_id) == ("mono8", 4, want["frame_id"])
    np.testing.assert_array_equal(ros.data, pixels.ravel())
    ours = decode_image_cdr(_bytes("image_mono8.cdr"))
    assert (ours.stamp_ns, bytes(ours.data)) == (want["stamp_ns"], pixels.tobytes())
    for name in ("image_mono8.cdr", "frame_mono8.pb"):  # the service's two raw frames
        frame = decode_frame(_bytes(name), INDEX[name]["zenoh_encoding"], sequence=42)
        np.testing.assert_array_equal(frame.image, pixels)
        assert (frame.stamp_ns, frame.frame_id, frame.sequence) == (
            want["stamp_ns"],
            want["frame_id"],
            42,
        )
    pb = RawImage.FromString(_bytes("frame_mono8.pb"))
    assert (pb.encoding, pb.width, pb.height, pb.data) == ("mono8", 4, 3, pixels.tobytes())
    assert INDEX["frame_mono8.pb"]["values"] == want


def test_frames_from_independent_encoders(store) -> None:
    """sensor_msgs/Image from rosbags and foxglove.RawImage from the protobuf runtime, built
    from vectors.json, are frames the service decodes; rosbags writes the vector's bytes."""
    want = INDEX["image_mono8.cdr"]["values"]
    pixels = np.array(want["data"], np.uint8)
    Image, Header, Time = (
        store.types[t]
        for t in ("sensor_msgs/msg/Image", "std_msgs/msg/Header", "builtin_interfaces/msg/Time")
    )
    sec, nsec = divmod(want["stamp_ns"], 10**9)
    ros = Image(
        header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=want["frame_id"]),
        height=want["height"],
        width=want["width"],
        encoding=want["encoding"],
        is_bigendian=0,
        step=want["step"],
        data=pixels,
    )
    cdr = bytes(store.serialize_cdr(ros, "sensor_msgs/msg/Image"))
    assert cdr == _bytes("image_mono8.cdr")
    pb = RawImage(
        frame_id=want["frame_id"],
        width=want["width"],
        height=want["height"],
        encoding=want["encoding"],
        step=want["step"],
        data=pixels.tobytes(),
    )
    pb.timestamp.FromNanoseconds(want["stamp_ns"])
    for payload, encoding in (
        (cdr, INDEX["image_mono8.cdr"]["zenoh_encoding"]),
        (pb.SerializeToString(), INDEX["frame_mono8.pb"]["zenoh_encoding"]),
    ):
        frame = decode_frame(payload, encoding)
        np.testing.assert_array_equal(frame.image.ravel(), pixels)
        assert (frame.stamp_ns, frame.frame_id) == (want["stamp_ns"], want["frame_id"])


def test_attachment() -> None:
    want = INDEX["attachment.bin"]["values"]
    seq, stamp, gid = ze.z_deserialize(
        tuple[ze.Int64, ze.Int64, bytes], zenoh.ZBytes(_bytes("attachment.bin"))
    )
    assert (seq, stamp, gid.hex()) == (want["sequence"], want["timestamp_ns"], want["gid"])
    a = Attachment.decode(_bytes("attachment.bin"))
    assert (a.sequence, a.timestamp_ns, a.gid.hex()) == (seq, stamp, want["gid"])


def test_spherefast_attachment() -> None:
    want = INDEX["attachment_v1.bin"]["values"]
    data = _bytes("attachment_v1.bin")
    got = ze.z_deserialize(tuple[ze.UInt64, ze.Int64, ze.UInt64], zenoh.ZBytes(data))
    assert got == (want["sequence"], want["stamp_ns"], want["request_id"])
    assert WireAttachment.decode(data) == WireAttachment(*got)
    # Written with zenoh-ext's serializer (another binding's way to make it): the same bytes.
    ser = ze.z_serialize((ze.UInt64(got[0]), ze.Int64(got[1]), ze.UInt64(got[2])))
    assert ser.to_bytes() == data
