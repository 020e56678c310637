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
    COMPRESSED_SCHEMA,
    RAW_SCHEMA,
    CodecError,
    ErrorCode,
    compressed_size_wh,
    decode_error,
    decode_frame,
    decode_keypoints,
    encode_compressed_frame,
    encode_error,
    encode_keypoints,
    encode_raw_frame,
    split_frame,
    wrap_frame_message,
)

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
    return wrap_frame_message(RAW_SCHEMA, msg.SerializeToString(), sequence=1)


def compressed_payload(data: bytes, fmt: str) -> bytes:
    msg = CompressedImage(format=fmt, data=data)
    return wrap_frame_message(COMPRESSED_SCHEMA, msg.SerializeToString())


def png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    chunk = struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


# Frames ---------------------------------------------------------------------------


def test_raw_mono8_round_trip_keeps_metadata():
    frame = decode_frame(
        encode_raw_frame(GRAY, frame_id="cam0", sequence=2**40, stamp_ns=123456789012)
    )
    np.testing.assert_array_equal(frame.image, GRAY)
    assert (frame.frame_id, frame.sequence, frame.stamp_ns) == ("cam0", 2**40, 123456789012)
    assert (frame.schema, frame.encoding) == (RAW_SCHEMA, "mono8")


def test_raw_message_bytes_are_the_foxglove_message():
    payload = encode_raw_frame(BGR, sequence=5)
    schema, seq, message = split_frame(payload)
    msg = RawImage.FromString(message)
    assert (schema, seq, msg.encoding, msg.width, msg.height, msg.step) == (
        RAW_SCHEMA,
        5,
        "bgr8",
        32,
        24,
        96,
    )
    assert decode_frame(payload).message == message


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
    frame = decode_frame(encode_compressed_frame(BGR, fmt, sequence=9, stamp_ns=42))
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
    np.testing.assert_array_equal(decode_frame(compressed_payload(data, "png")).image, BGR)
    img16 = RNG.integers(0, 65536, (24, 32), dtype=np.uint16)
    data = cv2.imencode(".png", img16)[1].tobytes()
    np.testing.assert_array_equal(decode_frame(compressed_payload(data, "png")).image, img16 >> 8)


def test_compressed_headers_give_the_size():
    for fmt in ("png", "jpeg"):
        data = cv2.imencode("." + fmt, BGR)[1].tobytes()
        assert compressed_size_wh(data, fmt) == (32, 24)


def test_png_bomb_is_refused_from_its_header():
    # 100000 x 100000 claimed by a 33-byte header: refused before any pixel is decoded.
    with pytest.raises(CodecError, match="more than 1000000 pixels") as info:
        decode_frame(compressed_payload(png_header(100_000, 100_000), "png"), max_pixels=1_000_000)
    assert info.value.code is ErrorCode.TOO_LARGE


def test_jpeg_too_large_is_refused_from_its_header():
    data = cv2.imencode(".jpg", BGR)[1].tobytes()
    with pytest.raises(CodecError, match="32x24, more than 100 pixels") as info:
        decode_frame(compressed_payload(data, "jpeg"), max_pixels=100)
    assert info.value.code is ErrorCode.TOO_LARGE


def test_raw_too_large():
    with pytest.raises(CodecError, match="more than 10 pixels") as info:
        decode_frame(raw_payload(), max_pixels=10)
    assert info.value.code is ErrorCode.TOO_LARGE


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"SFFR", "too short"),
        (b"XXXX" + bytes(12), "magic"),
        (struct.pack("<4sHBBQ", b"SFFR", 9, 1, 0, 0), "version is 9"),
        (struct.pack("<4sHBBQ", b"SFFR", 1, 7, 0, 0), "kind 7"),
        (struct.pack("<4sHBBQ", b"SFFR", 1, 1, 0, 0) + b"\xff\xff\xff", "does not parse"),
    ],
)
def test_malformed_envelopes(payload, match):
    with pytest.raises(CodecError, match=match) as info:
        decode_frame(payload)
    assert info.value.code is ErrorCode.BAD_FRAME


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
        decode_frame(compressed_payload(b"\x00\x00\x00\x01", "h264"))
    assert info.value.code is ErrorCode.UNSUPPORTED_ENCODING


@pytest.mark.parametrize(
    ("ext", "fmt"), [(".webp", "webp"), (".jpg", "bgr8; jpeg compressed bgr8"), (".png", "")]
)
def test_the_wire_takes_every_compressed_format_a_recording_may_hold(ext, fmt):
    """One compressed decoder: what `process` reads offline, the service reads too."""
    img = np.dstack([GRAY, GRAY // 2, 255 - GRAY])
    data = cv2.imencode(ext, img, [cv2.IMWRITE_WEBP_QUALITY, 101] if ext == ".webp" else [])[1]
    frame = decode_frame(compressed_payload(data.tobytes(), fmt))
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
        decode_frame(compressed_payload(data, fmt))
    assert info.value.code is ErrorCode.BAD_FRAME


def test_encoders_refuse_what_they_cannot_send():
    with pytest.raises(CodecError, match="float32"):
        encode_raw_frame(np.zeros((4, 4), np.float32))
    with pytest.raises(CodecError, match="'bmp' is not png or jpeg"):
        encode_compressed_frame(GRAY, "bmp")
    with pytest.raises(CodecError, match="not an image"):
        wrap_frame_message("foxglove.Log", b"")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64), st.integers(0, 2))
def test_random_bytes_raise_only_codec_errors(tail, kind):
    payload = struct.pack("<4sHBBQ", b"SFFR", 1, kind, 0, 0) + tail
    try:
        frame = decode_frame(payload, max_pixels=4096)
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
def test_keypoints_round_trip(n):
    kps = fake_keypoints(n, truncated=n == 5000)
    payload = encode_keypoints(
        kps,
        frame_id="cam0",
        sequence=77,
        stamp_ns=-5,
        settings={"threshold": 20, "n": 9, "ring": "lens"},
        timing={"detect_s": 0.0123, "total_s": 0.015},
    )
    got = decode_keypoints(payload)
    np.testing.assert_array_equal(got.xy, kps.xy)
    np.testing.assert_array_equal(got.bearings, kps.bearings)
    np.testing.assert_array_equal(got.scores, kps.scores)
    assert (len(got), got.truncated, got.image_size_hw) == (n, n == 5000, (240, 320))
    assert (got.frame_id, got.sequence, got.stamp_ns) == ("cam0", 77, -5)
    assert got.settings == {"threshold": 20, "n": 9, "ring": "lens"}
    assert got.timing == {"queue_s": 0.0, "decode_s": 0.0, "detect_s": 0.0123, "total_s": 0.015}
    assert len(payload) % 4 == 0 and len(payload) - n * 24 < 200  # compact: 24 B a keypoint


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda p: b"XXXX" + p[4:], "magic"),
        (lambda p: p[:4] + struct.pack("<H", 2) + p[6:], "version 2"),
        (lambda p: p[:-4], "header says"),
        (lambda p: p[:10], "too short"),
        (lambda p: p + b"\0" * 24, "header says"),
    ],
)
def test_corrupt_keypoints(mutate, match):
    payload = encode_keypoints(fake_keypoints(3))
    with pytest.raises(CodecError, match=match) as info:
        decode_keypoints(mutate(payload))
    assert info.value.code is ErrorCode.BAD_KEYPOINTS


def test_keypoints_encoder_checks_its_input():
    kps = fake_keypoints(3)
    with pytest.raises(CodecError, match="unknown timing keys"):
        encode_keypoints(kps, timing={"gpu_s": 1.0})
    kps.scores = kps.scores[:2]
    with pytest.raises(CodecError, match="3 pixels, 3 bearings and 2 scores"):
        encode_keypoints(kps)


def test_error_payload_round_trip():
    assert decode_error(encode_error(ErrorCode.BUSY, "3 waiting")) == ("busy", "3 waiting")
    assert decode_error(b"not json") == ("unknown", "not json")
