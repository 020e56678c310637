"""Wire codecs: frames (Foxglove RawImage/CompressedImage in an SFFR envelope), keypoints."""

from __future__ import annotations

import struct
import zlib
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from hypothesis import given, settings
from hypothesis import strategies as st

from spherefast_service.codec import (
    COMPRESSED_ENCODING,
    FRAME_ENCODINGS,
    KEYPOINTS_CDR_ENCODING,
    KEYPOINTS_ENCODING,
    RAW_SCHEMA,
    REPLY_PARAMETER,
    ROS_COMPRESSED_ENCODING,
    ROS_RAW_ENCODING,
    CodecError,
    ErrorCode,
    WireAttachment,
    compressed_size_wh,
    decode_error,
    decode_frame,
    decode_keypoints,
    encode_compressed_frame,
    encode_error,
    encode_frame,
    encode_keypoints,
    encode_raw_frame,
    keypoints_message,
)
from spherefast_service.codec.wire import reply_family, split_encoding

RNG = np.random.default_rng(7)
GRAY = RNG.integers(0, 256, (24, 32), dtype=np.uint8)
BGR = RNG.integers(0, 256, (24, 32, 3), dtype=np.uint8)


def raw_payload(**fields) -> bytes:
    msg = RawImage(
        **{
            "width": 32,
            "height": 24,
            "encoding": "mono8",
            "step": 32,
            "data": GRAY.tobytes(),
            **fields,
        }
    )
    return msg.SerializeToString()


def compressed_payload(data: bytes, fmt: str) -> tuple[bytes, str]:
    return CompressedImage(format=fmt, data=data).SerializeToString(), COMPRESSED_ENCODING


def png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    chunk = struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


# Frames ---------------------------------------------------------------------------


@pytest.mark.parametrize("cdr", [False, True])
def test_raw_mono8_round_trip_keeps_metadata(cdr):
    payload, encoding = encode_frame(GRAY, cdr=cdr, frame_id="cam0", stamp_ns=123456789012)
    frame = decode_frame(payload, encoding, sequence=2**40)
    np.testing.assert_array_equal(frame.image, GRAY)
    assert (frame.frame_id, frame.sequence, frame.stamp_ns) == ("cam0", 2**40, 123456789012)
    schema = "sensor_msgs/msg/Image" if cdr else RAW_SCHEMA
    assert (frame.schema, frame.encoding) == (schema, "mono8")
    assert encoding == f"{split_encoding(encoding)[0]};{schema}"


def test_raw_message_bytes_are_the_foxglove_message():
    payload = encode_raw_frame(BGR, stamp_ns=5)
    msg = RawImage.FromString(payload)
    assert (msg.encoding, msg.width, msg.height, msg.step, msg.data) == (
        "bgr8",
        32,
        24,
        96,
        BGR.tobytes(),
    )
    assert msg.SerializeToString() == payload  # the runtime's own bytes
    assert decode_frame(payload).message == payload


def test_rgb8_is_swapped_to_bgr():
    frame = decode_frame(encode_raw_frame(BGR[..., ::-1], encoding="rgb8"))
    np.testing.assert_array_equal(frame.image, BGR)


def test_mono16_is_scaled_to_8_bits():
    img16 = RNG.integers(0, 65536, (24, 32), dtype=np.uint16)
    frame = decode_frame(encode_raw_frame(img16))
    np.testing.assert_array_equal(frame.image, (img16 >> 8).astype(np.uint8))
    assert frame.encoding == "mono16"


def test_padded_step_is_honoured():
    padded = np.zeros((24, 40), np.uint8)
    padded[:, :32] = GRAY
    frame = decode_frame(raw_payload(step=40, data=padded.tobytes()))
    np.testing.assert_array_equal(frame.image, GRAY)


@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_compressed_round_trip(fmt):
    for cdr in (False, True):
        payload, encoding = encode_frame(BGR, fmt, cdr=cdr, stamp_ns=42)
        assert encoding == (ROS_COMPRESSED_ENCODING if cdr else COMPRESSED_ENCODING)
        frame = decode_frame(payload, encoding, sequence=9)
        assert (frame.image.shape, frame.sequence, frame.stamp_ns, frame.encoding) == (
            (24, 32, 3),
            9,
            42,
            fmt,
        )
        if fmt == "png":  # lossless
            np.testing.assert_array_equal(frame.image, BGR)


def test_png_alpha_and_16_bit_are_normalised():
    bgra = np.dstack([BGR, np.full((24, 32), 255, np.uint8)])
    data = cv2.imencode(".png", bgra)[1].tobytes()
    np.testing.assert_array_equal(decode_frame(*compressed_payload(data, "png")).image, BGR)
    img16 = RNG.integers(0, 65536, (24, 32), dtype=np.uint16)
    data = cv2.imencode(".png", img16)[1].tobytes()
    np.testing.assert_array_equal(decode_frame(*compressed_payload(data, "png")).image, img16 >> 8)


def test_compressed_headers_give_the_size():
    for fmt in ("png", "jpeg"):
        data = cv2.imencode("." + fmt, BGR)[1].tobytes()
        assert compressed_size_wh(data, fmt) == (32, 24)


def test_png_bomb_is_refused_from_its_header():
    # 100000 x 100000 claimed by a 33-byte header: refused before any pixel is decoded.
    with pytest.raises(CodecError, match="more than 1000000 pixels") as info:
        decode_frame(*compressed_payload(png_header(100_000, 100_000), "png"), max_pixels=1_000_000)
    assert info.value.code is ErrorCode.TOO_LARGE


def test_jpeg_too_large_is_refused_from_its_header():
    data = cv2.imencode(".jpg", BGR)[1].tobytes()
    with pytest.raises(CodecError, match="32x24, more than 100 pixels") as info:
        decode_frame(*compressed_payload(data, "jpeg"), max_pixels=100)
    assert info.value.code is ErrorCode.TOO_LARGE


def test_raw_too_large():
    with pytest.raises(CodecError, match="more than 10 pixels") as info:
        decode_frame(raw_payload(), max_pixels=10)
    assert info.value.code is ErrorCode.TOO_LARGE


@pytest.mark.parametrize(
    ("payload", "encoding", "match"),
    [
        (b"\xff\xff\xff", "application/protobuf;foxglove.RawImage", "does not parse"),
        (b"\x00\x01\x00", ROS_RAW_ENCODING, "shorter than its header"),
        (b"\x00\x00\x00\x00" + bytes(8), ROS_RAW_ENCODING, "not CDR little-endian"),
        (b"\x00\x01\x00\x00" + bytes(8), ROS_COMPRESSED_ENCODING, "needs"),
    ],
)
def test_malformed_messages(payload, encoding, match):
    with pytest.raises(CodecError, match=match) as info:
        decode_frame(payload, encoding)
    assert info.value.code is ErrorCode.BAD_FRAME


@pytest.mark.parametrize(
    "encoding",
    ["zenoh/bytes", "", "application/protobuf", "application/cdr;std_msgs/msg/String"],
)
def test_a_frame_needs_one_of_the_four_encodings(encoding):
    with pytest.raises(CodecError, match="expected one of") as info:
        decode_frame(encode_raw_frame(GRAY), encoding)
    assert info.value.code is ErrorCode.UNSUPPORTED_ENCODING
    assert len(FRAME_ENCODINGS) == 4
    # ROS 1 style type names are taken as the ROS 2 ones
    frame = decode_frame(encode_raw_frame(GRAY, cdr=True), "application/cdr;sensor_msgs/Image")
    np.testing.assert_array_equal(frame.image, GRAY)


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"step": 31}, "step 31 is less than"),
        ({"data": GRAY.tobytes()[:-1]}, "data is 767 bytes"),
        ({"width": 0}, "empty"),
    ],
)
def test_inconsistent_raw_images(fields, match):
    with pytest.raises(CodecError, match=match) as info:
        decode_frame(raw_payload(**fields))
    assert info.value.code is ErrorCode.BAD_FRAME


def test_unsupported_raw_encoding():
    with pytest.raises(CodecError, match="'nv21' is not one of") as info:
        decode_frame(raw_payload(encoding="nv21"))
    assert info.value.code is ErrorCode.UNSUPPORTED_ENCODING


def test_unsupported_compressed_format():
    with pytest.raises(CodecError, match="unsupported compressed format 'h264'") as info:
        decode_frame(*compressed_payload(b"\x00\x00\x00\x01", "h264"))
    assert info.value.code is ErrorCode.UNSUPPORTED_ENCODING


@pytest.mark.parametrize(
    ("ext", "fmt"), [(".webp", "webp"), (".jpg", "bgr8; jpeg compressed bgr8"), (".png", "")]
)
def test_the_wire_takes_every_compressed_format_a_recording_may_hold(ext, fmt):
    """One compressed decoder: what `process` reads offline, the service reads too."""
    img = np.dstack([GRAY, GRAY // 2, 255 - GRAY])
    data = cv2.imencode(ext, img, [cv2.IMWRITE_WEBP_QUALITY, 101] if ext == ".webp" else [])[1]
    frame = decode_frame(*compressed_payload(data.tobytes(), fmt))
    assert frame.image.shape == img.shape
    if ext != ".jpg":  # lossless
        np.testing.assert_array_equal(frame.image, img)


@pytest.mark.parametrize(
    ("data", "fmt", "match"),
    [
        (cv2.imencode(".png", GRAY)[1].tobytes(), "jpeg", "no JPEG header"),
        (b"\xff\xd8\xff\xda\x00\x02", "jpeg", "no frame header"),
        (png_header(32, 24) + b"garbage", "png", "does not decode"),
    ],
)
def test_corrupt_compressed_data(data, fmt, match):
    with pytest.raises(CodecError, match=match) as info:
        decode_frame(*compressed_payload(data, fmt))
    assert info.value.code is ErrorCode.BAD_FRAME


def test_encoders_refuse_what_they_cannot_send():
    with pytest.raises(CodecError, match="float32"):
        encode_raw_frame(np.zeros((4, 4), np.float32))
    with pytest.raises(CodecError, match="'bmp' is not png or jpeg"):
        encode_compressed_frame(GRAY, "bmp")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64), st.sampled_from(FRAME_ENCODINGS), st.booleans())
def test_random_bytes_raise_only_codec_errors(tail, encoding, cdr_header):
    payload = (b"\x00\x01\x00\x00" if cdr_header else b"") + tail
    try:
        frame = decode_frame(payload, encoding, max_pixels=4096)
    except CodecError as exc:
        assert exc.code in (
            ErrorCode.BAD_FRAME,
            ErrorCode.UNSUPPORTED_ENCODING,
            ErrorCode.TOO_LARGE,
        )
    else:
        assert frame.image.dtype == np.uint8 and frame.image.size <= 4096


# Keypoints ------------------------------------------------------------------------


def fake_keypoints(n: int, truncated: bool = False) -> SimpleNamespace:
    rng = np.random.default_rng(n)
    b = rng.normal(size=(n, 3))
    return SimpleNamespace(
        xy=rng.uniform(0, 300, (n, 2)).astype(np.float32),
        bearings=(b / np.linalg.norm(b, axis=1, keepdims=True)).astype(np.float32),
        scores=rng.uniform(0, 100, n).astype(np.float32),
        truncated=truncated,
        image_size_hw=(240, 320),
    )


@pytest.mark.parametrize("n", [0, 1, 5000])
@pytest.mark.parametrize("family", ["application/protobuf", "application/cdr"])
def test_keypoints_round_trip(n, family):
    kps = fake_keypoints(n, truncated=n == 5000)
    msg = keypoints_message(
        kps,
        frame_id="cam0",
        sequence=77,
        stamp_ns=5,
        settings={"threshold": 20, "n": 9, "ring": "lens"},
        timing={"detect_s": 0.0123, "total_s": 0.015},
    )
    payload, encoding = encode_keypoints(msg, family)
    assert encoding == (KEYPOINTS_CDR_ENCODING if family.endswith("cdr") else KEYPOINTS_ENCODING)
    got = decode_keypoints(payload, encoding)
    np.testing.assert_array_equal(got.xy, kps.xy)
    np.testing.assert_array_equal(got.bearings, kps.bearings)
    np.testing.assert_array_equal(got.scores, kps.scores)
    assert (len(got), got.truncated, got.image_size_hw) == (n, n == 5000, (240, 320))
    assert (got.frame_id, got.sequence, got.stamp_ns) == ("cam0", 77, 5)
    assert got.settings == {"threshold": 20, "n": 9, "ring": "lens"}
    assert got.timing == pytest.approx(
        {"queue_s": 0.0, "decode_s": 0.0, "detect_s": 0.0123, "total_s": 0.015}
    )
    assert (got.scales.size, got.angles.size, got.descriptors.size, got.descriptor) == (0, 0, 0, "")
    assert len(payload) - n * 24 < 200  # compact: 24 B a keypoint


@pytest.mark.parametrize("family", ["application/protobuf", "application/cdr"])
def test_keypoints_carry_scales_angles_and_descriptors(family):
    kps = fake_keypoints(4)
    rng = np.random.default_rng(3)
    kps.scales = np.array([1.0, 1.2, 1.44, 1.0], np.float32)
    kps.angles = rng.uniform(-np.pi, np.pi, 4).astype(np.float32)
    kps.descriptors = rng.integers(0, 256, (4, 32), dtype=np.uint8)
    kps.descriptor = "orb"
    got = decode_keypoints(*encode_keypoints(keypoints_message(kps), family))
    np.testing.assert_array_equal(got.scales, kps.scales)
    np.testing.assert_array_equal(got.angles, kps.angles)
    np.testing.assert_array_equal(got.descriptors, kps.descriptors)
    assert got.descriptor == "orb"
    kps.descriptors = np.zeros(33, np.uint8)
    with pytest.raises(CodecError, match="33 descriptor bytes for 4 keypoints"):
        keypoints_message(kps)
    kps.descriptors, kps.angles = None, np.zeros(3)
    with pytest.raises(CodecError, match="3 angles for 4 keypoints"):
        keypoints_message(kps)


def test_keypoints_decoders_refuse_other_encodings_and_bytes():
    msg = keypoints_message(fake_keypoints(3))
    payload, _ = encode_keypoints(msg)
    for encoding in ("zenoh/bytes", "application/protobuf;foxglove.RawImage"):
        with pytest.raises(CodecError, match="keypoints encoding is") as info:
            decode_keypoints(payload, encoding)
        assert info.value.code is ErrorCode.BAD_KEYPOINTS
    cdr, encoding = encode_keypoints(msg, "application/cdr")
    with pytest.raises(CodecError, match="spherefast_msgs/msg/Keypoints") as info:
        decode_keypoints(cdr[:-40], encoding)
    assert info.value.code is ErrorCode.BAD_KEYPOINTS


def test_keypoints_encoder_checks_its_input():
    kps = fake_keypoints(3)
    with pytest.raises(CodecError, match="unknown timing keys"):
        keypoints_message(kps, timing={"gpu_s": 1.0})
    kps.scores = kps.scores[:2]
    with pytest.raises(CodecError, match="3 pixels, 3 bearings and 2 scores"):
        keypoints_message(kps)


# The attachment and the reply family -----------------------------------------------


def test_attachment_layout_and_later_versions():
    att = WireAttachment(sequence=2**63 + 1, stamp_ns=-5, request_id=9)
    data = att.encode()
    assert data == struct.pack("<QqQ", 2**63 + 1, -5, 9)
    assert WireAttachment.decode(data) == att
    assert WireAttachment.decode(data + b"later fields") == att  # a later minor version
    assert WireAttachment.decode(None) == WireAttachment(0, 0, 0)
    with pytest.raises(CodecError, match="attachment is 8 bytes") as info:
        WireAttachment.decode(data[:8])
    assert info.value.code is ErrorCode.BAD_REQUEST
    with pytest.raises(CodecError, match="out of range"):
        WireAttachment(sequence=-1).encode()


def test_the_attachment_is_the_zenoh_ext_serialisation_of_three_integers():
    """So a C, C++, Rust or Python client may also write it with zenoh-ext's serializer."""
    import zenoh
    from zenoh.ext import Int64, UInt64, z_deserialize, z_serialize

    data = WireAttachment(7, 1_700_000_000_250_000_000, 3).encode()
    got = z_deserialize(tuple[UInt64, Int64, UInt64], zenoh.ZBytes(data))
    assert got == (7, 1_700_000_000_250_000_000, 3)
    ser = z_serialize((UInt64(7), Int64(1_700_000_000_250_000_000), UInt64(3))).to_bytes()
    assert ser == data


def test_reply_family():
    from spherefast_warp.config import BUILD_KEYS, FRAME_KEYS

    assert REPLY_PARAMETER == "reply" and REPLY_PARAMETER not in (*FRAME_KEYS, *BUILD_KEYS)
    assert reply_family(None, ROS_RAW_ENCODING) == "application/cdr"
    assert reply_family(None, COMPRESSED_ENCODING) == "application/protobuf"
    assert reply_family("CDR", COMPRESSED_ENCODING) == "application/cdr"
    assert reply_family("protobuf", ROS_RAW_ENCODING) == "application/protobuf"
    with pytest.raises(CodecError, match="reply='json'") as info:
        reply_family("json", ROS_RAW_ENCODING)
    assert info.value.code is ErrorCode.BAD_REQUEST


def test_error_payload_round_trip():
    assert decode_error(encode_error(ErrorCode.BUSY, "3 waiting")) == ("busy", "3 waiting")
    assert decode_error(b"not json") == ("unknown", "not json")
