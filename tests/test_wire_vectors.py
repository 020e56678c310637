"""The committed golden wire vectors (tests/golden/wire/, made by tools/make_wire_vectors.py).

Each file is decoded by this project's decoders and by independent ones (rosbags for CDR,
the protoc-generated and Foxglove classes for protobuf, zenoh-ext for the attachment) and
compared with the values vectors.json states; and today's encoders must still write the
committed bytes, so that a wire change is always a deliberate one.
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
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from spherefast_service.codec import decode_frame, decode_keypoints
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


def _check_keypoints(got, want: dict) -> None:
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


def test_keypoints_sfkp() -> None:
    want = INDEX["keypoints.sfkp"]["values"]
    got = decode_keypoints(_bytes("keypoints.sfkp"))
    _check_keypoints(got, want)
    assert [round(v * 1e6) for v in got.timing.values()] == want["timing_us"]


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
    frame = decode_frame(_bytes("frame_mono8.sffr"))
    np.testing.assert_array_equal(frame.image, pixels)
    assert (frame.stamp_ns, frame.frame_id, frame.sequence) == (
        want["stamp_ns"],
        want["frame_id"],
        42,
    )


def test_attachment() -> None:
    want = INDEX["attachment.bin"]["values"]
    seq, stamp, gid = ze.z_deserialize(
        tuple[ze.Int64, ze.Int64, bytes], zenoh.ZBytes(_bytes("attachment.bin"))
    )
    assert (seq, stamp, gid.hex()) == (want["sequence"], want["timestamp_ns"], want["gid"])
    a = Attachment.decode(_bytes("attachment.bin"))
    assert (a.sequence, a.timestamp_ns, a.gid.hex()) == (seq, stamp, want["gid"])
