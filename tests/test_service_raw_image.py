"""The one raw-image decoder: every sensor_msgs/Image encoding a camera driver emits.

Pixels are encoded here by hand from the encodings' definitions (NumPy: channel orders,
byte orders, the Bayer mosaics, BT.601 video-range YUV 4:2:2), the CDR messages by rosbags
(an independent ROS 2 serialiser), and decoded by the paths users take: an MCAP recording
(``process``, ``replay``) and a Foxglove ``RawImage`` on the wire (the service).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

from spherefast_service.codec import (
    RAW_ENCODINGS,
    ROS_RAW_ENCODING,
    CodecError,
    ErrorCode,
    ImageDecodeError,
    decode_frame,
    decode_raw_image,
    encode_raw_frame,
)
from spherefast_service.codec.messages import RosImage, encode_image_cdr
from spherefast_service.mcap_input import ImageMessage, McapImageReader

H, W = 24, 32
_YY, _XX = np.mgrid[0:H, 0:W]
#: A BGR scene whose channels differ: blue ramps down the rows, red along the columns.
#: Columns come in equal pairs, so 4:2:2 chroma subsampling loses nothing.
BGR = np.dstack([40 + 4 * _YY, np.full((H, W), 128), 30 + 5 * (_XX // 2 * 2)]).astype(np.uint8)
GRAY = (BGR[..., 0] // 2 + BGR[..., 2] // 2).astype(np.uint8)
#: For the Bayer mosaics: linear ramps, on which bilinear demosaicing is exact.
RAMPS = np.dstack([40 + 4 * _YY, np.full((H, W), 128), 30 + 5 * _XX]).astype(np.uint8)
_CHANNEL = {"b": 0, "g": 1, "r": 2}


def _mosaic(bgr: np.ndarray, pattern: str) -> np.ndarray:
    """A Bayer mosaic: ``pattern`` names the colours of the top-left 2x2 block, row by row."""
    out = np.empty(bgr.shape[:2], bgr.dtype)
    for i, colour in enumerate(pattern):
        dy, dx = divmod(i, 2)
        out[dy::2, dx::2] = bgr[dy::2, dx::2, _CHANNEL[colour]]
    return out


def _yuv422(bgr: np.ndarray, order: str) -> np.ndarray:
    """ITU-R BT.601 video-range YUV 4:2:2 as ``[H, W, 2]``: ``order`` "uyvy" or "yuyv"."""
    b, g, r = (bgr[..., i].astype(np.float64) / 255.0 for i in range(3))
    y = 16 + 65.481 * r + 128.553 * g + 24.966 * b
    u = 128 - 37.797 * r - 74.203 * g + 112.0 * b
    v = 128 + 112.0 * r - 93.786 * g - 18.214 * b
    chroma = np.empty(bgr.shape[:2])
    chroma[:, 0::2], chroma[:, 1::2] = u[:, 0::2], v[:, 0::2]
    pair = (chroma, y) if order == "uyvy" else (y, chroma)
    return np.rint(np.dstack(pair)).astype(np.uint8)


def _u16(img8: np.ndarray) -> np.ndarray:
    return img8.astype(np.uint16) * 257  # 0..255 onto 0..65535: >> 8 gives img8 back


#: encoding -> (buffer array, expected decoded image, largest allowed difference)
CASES: dict[str, tuple[np.ndarray, np.ndarray, int]] = {
    "mono8": (GRAY, GRAY, 0),
    "8UC1": (GRAY, GRAY, 0),
    "mono16": (_u16(GRAY), GRAY, 0),
    "16UC1": (_u16(GRAY), GRAY, 0),
    "bgr8": (BGR, BGR, 0),
    "8UC3": (BGR, BGR, 0),
    "rgb8": (BGR[..., ::-1], BGR, 0),
    "bgra8": (np.dstack([BGR, np.full((H, W), 7, np.uint8)]), BGR, 0),
    "8UC4": (np.dstack([BGR, np.full((H, W), 7, np.uint8)]), BGR, 0),
    "rgba8": (np.dstack([BGR[..., ::-1], np.full((H, W), 7, np.uint8)]), BGR, 0),
    "bgr16": (_u16(BGR), BGR, 0),
    "rgb16": (_u16(BGR[..., ::-1]), BGR, 0),
    "bgra16": (_u16(np.dstack([BGR, np.zeros((H, W), np.uint8)])), BGR, 0),
    "rgba16": (_u16(np.dstack([BGR[..., ::-1], np.zeros((H, W), np.uint8)])), BGR, 0),
    "yuv422": (_yuv422(BGR, "uyvy"), BGR, 1),
    "uyvy": (_yuv422(BGR, "uyvy"), BGR, 1),
    "yuyv": (_yuv422(BGR, "yuyv"), BGR, 1),
    "yuv422_yuy2": (_yuv422(BGR, "yuyv"), BGR, 1),
    "32FC1": (GRAY.astype(np.float32) / 255.0, GRAY, 0),
    **{f"bayer_{p}8": (_mosaic(RAMPS, p), RAMPS, 0) for p in ("rggb", "bggr", "gbrg", "grbg")},
    **{
        f"bayer_{p}16": (_u16(_mosaic(RAMPS, p)), RAMPS, 0)
        for p in ("rggb", "bggr", "gbrg", "grbg")
    },
}


def _check(got: np.ndarray, want: np.ndarray, tol: int, encoding: str) -> None:
    assert got.dtype == np.uint8 and got.shape == want.shape and got.flags.c_contiguous
    diff = np.abs(got.astype(int) - want)
    if encoding.startswith("bayer"):
        diff = diff[2:-2, 2:-2]  # bilinear demosaicing is exact on ramps, inside the border
    assert diff.max() <= tol, f"{encoding}: off by {diff.max()}"


def test_every_documented_encoding_has_a_case():
    assert {e.lower() for e in CASES} == set(RAW_ENCODINGS)


def _rows(buffer: np.ndarray, big_endian: bool, pad: int) -> tuple[bytes, int]:
    """The buffer's bytes, rows padded with ``pad`` junk bytes: (data, step)."""
    order = ">" if big_endian else "<"
    rows = np.ascontiguousarray(buffer, buffer.dtype.newbyteorder(order)).reshape(H, -1)
    raw = rows.view(np.uint8).reshape(H, -1)
    padded = np.concatenate([raw, np.full((H, pad), 0xEE, np.uint8)], axis=1)
    return padded.tobytes(), padded.shape[1]


@pytest.mark.parametrize("encoding", sorted(CASES))
@pytest.mark.parametrize(("big_endian", "pad"), [(False, 0), (True, 0), (False, 13)])
def test_decode_every_encoding(encoding, big_endian, pad):
    buffer, want, tol = CASES[encoding]
    data, step = _rows(buffer, big_endian, pad)
    got = decode_raw_image(
        data, width=W, height=H, encoding=encoding, step=step, is_bigendian=big_endian
    )
    _check(got, want, tol, encoding)


def test_a_ros2_bag_of_every_encoding_written_by_rosbags(tmp_path: Path):
    """rosbags serialises each sensor_msgs/Image (CDR); the MCAP reader decodes it."""
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as BagWriter
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image = ts.types["sensor_msgs/msg/Image"]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    names = sorted(CASES)
    with BagWriter(tmp_path / "bag", version=8, storage_plugin=StoragePlugin.MCAP) as bag:
        conns = {
            e: bag.add_connection(f"/cam_{i}/image_raw", Image.__msgtype__, typestore=ts)
            for i, e in enumerate(names)
        }
        for i, encoding in enumerate(names):
            big = i % 2 == 1  # half of them big-endian, every third padded
            data, step = _rows(CASES[encoding][0], big, 5 if i % 3 == 0 else 0)
            msg = Image(
                header=Header(stamp=Time(sec=1, nanosec=i), frame_id="cam"),
                height=H,
                width=W,
                encoding=encoding,
                is_bigendian=int(big),
                step=step,
                data=np.frombuffer(data, np.uint8),
            )
            bag.write(conns[encoding], 1_000 + i, ts.serialize_cdr(msg, Image.__msgtype__))
    (path,) = (tmp_path / "bag").glob("*.mcap")
    msgs = [m for m in McapImageReader(path) if isinstance(m, ImageMessage)]
    assert [m.skip_reason for m in msgs] == [None] * len(names)
    for m in msgs:
        encoding = names[int(m.topic.split("_")[1].split("/")[0])]
        _check(m.image, CASES[encoding][1], CASES[encoding][2], encoding)


@pytest.mark.parametrize("encoding", sorted(CASES))
def test_the_service_decodes_what_the_recording_path_decodes(encoding):
    """A Foxglove RawImage or a sensor_msgs Image on the wire goes through the same
    decoder: same pixels."""
    buffer, want, tol = CASES[encoding]
    data, step = _rows(buffer, False, 3)
    msg = RawImage(width=W, height=H, encoding=encoding, step=step, data=data)
    frame = decode_frame(msg.SerializeToString())
    _check(frame.image, want, tol, encoding)
    offline = decode_raw_image(data, width=W, height=H, encoding=encoding, step=step)
    np.testing.assert_array_equal(frame.image, offline)
    ros = encode_image_cdr(RosImage(5, "cam", H, W, encoding, False, step, data))
    np.testing.assert_array_equal(decode_frame(ros, ROS_RAW_ENCODING).image, offline)


def test_replay_forwards_a_bgra8_foxglove_image_the_service_now_decodes(tmp_path: Path):
    """The drift this decoder removed: ``process`` read bgra8 but the service refused it."""
    from mcap_protobuf.writer import Writer as ProtobufWriter

    from spherefast_service.replay import frame_payload

    bgra = CASES["bgra8"][0]
    path = tmp_path / "fg.mcap"
    with open(path, "wb") as fh:
        writer = ProtobufWriter(fh)
        msg = RawImage(
            frame_id="cam", width=W, height=H, encoding="bgra8", step=W * 4, data=bgra.tobytes()
        )
        writer.write_message("/cam/image", msg, log_time=1, publish_time=1)
        writer.finish()
    (image_msg,) = [m for m in McapImageReader(path) if isinstance(m, ImageMessage)]
    payload, encoding = frame_payload(image_msg)  # forwarded byte for byte
    assert payload == image_msg.record.data
    np.testing.assert_array_equal(decode_frame(payload, encoding).image, image_msg.image)
    np.testing.assert_array_equal(image_msg.image, BGR)


def test_32fc1_is_scaled_from_0_1_and_clipped():
    values = np.array([[0.0, 0.5, 1.0, 2.0, -1.0, np.nan, np.inf, -np.inf]], np.float32)
    got = decode_raw_image(values.tobytes(), width=8, height=1, encoding="32FC1")
    assert got.tolist() == [[0, 128, 255, 255, 0, 0, 0, 0]]


def test_encode_raw_frame_sends_any_layout_of_the_table():
    payload = encode_raw_frame(CASES["bayer_grbg8"][0], encoding="bayer_grbg8")
    frame = decode_frame(payload, sequence=4)
    assert (frame.sequence, frame.encoding) == (4, "bayer_grbg8")
    _check(frame.image, RAMPS, 0, "bayer_grbg8")
    with pytest.raises(CodecError, match="cannot send a uint8 image of shape .* as uyvy"):
        encode_raw_frame(GRAY, encoding="uyvy")  # YUV 4:2:2 is [H, W, 2]


@pytest.mark.parametrize(
    ("fields", "reason", "code", "match"),
    [
        (
            {"encoding": "nv21"},
            "unknown-encoding",
            ErrorCode.UNSUPPORTED_ENCODING,
            "raw encoding 'nv21' is not one of mono8, ",
        ),
        ({"width": 0}, "bad-size", ErrorCode.BAD_FRAME, "image size 0x24 is empty"),
        (
            {"width": 31, "encoding": "uyvy", "step": 62},
            "bad-size",
            ErrorCode.BAD_FRAME,
            "uyvy needs an even width, got 31",
        ),
        (
            {"step": 31},
            "bad-size",
            ErrorCode.BAD_FRAME,
            "step 31 is less than a mono8 row of 32 px",
        ),
        (
            {"data": bytes(W * H - 1)},
            "bad-size",
            ErrorCode.BAD_FRAME,
            "data is 767 bytes but mono8 32x24 with step 32 needs 768",
        ),
        ({"max_pixels": 100}, "too-large", ErrorCode.TOO_LARGE, "32x24, more than 100 pixels"),
    ],
)
def test_errors_are_one_typed_error_with_a_reason_and_a_wire_code(fields, reason, code, match):
    args = {"data": GRAY.tobytes(), "width": W, "height": H, "encoding": "mono8", **fields}
    with pytest.raises(ImageDecodeError, match=match) as info:
        decode_raw_image(args.pop("data"), **args)
    assert (info.value.reason, info.value.code) == (reason, code)
    assert isinstance(info.value, CodecError)


def test_a_mutable_buffer_is_copied_bytes_are_not_copied():
    buf = bytearray(GRAY.tobytes())
    got = decode_raw_image(buf, width=W, height=H, encoding="mono8")
    buf[0] ^= 0xFF  # the owner reuses its buffer: the decoded image must not change
    assert got[0, 0] == GRAY[0, 0]
    data = GRAY.tobytes()
    view = decode_raw_image(data, width=W, height=H, encoding="mono8")
    assert not view.flags.writeable  # a read-only view of the immutable bytes
