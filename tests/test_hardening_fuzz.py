"""Hostile input: every decoder ends in its typed error or a valid result.

Decoders fuzzed (hypothesis, seeded with ``derandomize`` so CI runs the same inputs):
frames (``decode_frame``, all four image encodings), keypoints (``decode_keypoints``,
protobuf and CDR), the attachment (``WireAttachment.decode``), error replies
(``decode_error``), calibration files (``spherefast_warp.camera.load``: OCamCalib text, model JSON,
YAML), MCAP inputs (``McapImageReader``) and service config files (``load_config``).
Inputs are random bytes, truncations, bit flips, headers whose fields are overwritten with
extreme values (a frame claiming 100000 x 100000 pixels, a CDR array count of 2^32 - 1, an
MCAP record length of 2^64 - 1) and structured messages with wrong types. Every call runs
under ``tracemalloc``: its peak Python/NumPy allocation must stay under :data:`ALLOC_LIMIT`
(the largest valid input here decodes into well under 1 MB), so a size taken from a header
and allocated before it is checked fails the test. Hypothesis' per-example deadline is the
hang guard.

Set ``SPHEREFAST_FUZZ_REPORT=FILE`` to write the number of inputs tried per decoder.
"""

from __future__ import annotations

import atexit
import base64
import collections
import json
import math
import os
import struct
import tracemalloc
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import Writer
from mcap_ros2.writer import Writer as Ros2Writer
from service_testing import write_calibrations

from spherefast_service.codec import (
    COMPRESSED_ENCODING,
    COMPRESSED_SCHEMA,
    FRAME_ENCODINGS,
    KEYPOINTS_CDR_ENCODING,
    KEYPOINTS_ENCODING,
    RAW_ENCODING,
    RAW_SCHEMA,
    CodecError,
    ImageDecodeError,
    WireAttachment,
    decode_compressed_image,
    decode_error,
    decode_frame,
    decode_keypoints,
    encode_frame,
    encode_keypoints,
    keypoints_message,
)
from spherefast_service.config import ConfigError, load_config
from spherefast_service.mcap_input import ImageMessage, McapImageReader, McapInputError, RawMessage
from spherefast_warp.camera import CameraModel
from spherefast_warp.camera import load as load_camera
from spherefast_warp.errors import CalibrationError

pytestmark = pytest.mark.slow

ALLOC_LIMIT = 32 << 20
TRIED: collections.Counter[str] = collections.Counter()
FUZZ = settings(
    max_examples=300,
    deadline=5000,  # ms: far above any honest decode here; a hang trips it
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


def _report() -> None:
    path = os.environ.get("SPHEREFAST_FUZZ_REPORT")
    if path and TRIED:
        Path(path).write_text(json.dumps(dict(sorted(TRIED.items())), indent=2) + "\n")


atexit.register(_report)


def bounded(decoder: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Run ``fn``, count the input, and fail if it allocated more than ALLOC_LIMIT."""
    TRIED[decoder] += 1
    tracemalloc.start()
    try:
        return fn(*args, **kwargs)
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert peak < ALLOC_LIMIT, f"{decoder}: {peak / 2**20:.0f} MB allocated"


def overwrite(data: bytes, at: int, value: bytes) -> bytes:
    at = at % max(1, len(data))
    return data[:at] + value + data[at + len(value) :]


EXTREMES = st.sampled_from(
    [
        b"\xff" * 8,
        b"\x00" * 8,
        struct.pack("<Q", 1 << 63),
        struct.pack("<I", 100000) * 2,
        struct.pack(">I", 100000) * 2,
        b"\x7f\xff\xff\xff",
    ]
)


def mutations(seed: bytes) -> st.SearchStrategy[bytes]:
    """Truncations, bit flips, extreme-value overwrites and appended junk of ``seed``."""
    n = len(seed)
    return st.one_of(
        st.integers(0, n - 1).map(lambda k: seed[:k]),
        st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, 7)), min_size=1, max_size=8).map(
            lambda flips: _flip(seed, flips)
        ),
        st.tuples(st.integers(0, n - 1), EXTREMES).map(lambda t: overwrite(seed, *t)),
        st.binary(min_size=1, max_size=64).map(lambda junk: seed + junk),
    )


def _flip(seed: bytes, flips: list[tuple[int, int]]) -> bytes:
    out = bytearray(seed)
    for at, bit in flips:
        out[at] ^= 1 << bit
    return bytes(out)


# Frames ----------------------------------------------------------------------------------

IMG = (np.arange(12 * 16, dtype=np.uint8).reshape(12, 16) * 7) % 251
FRAME_SEEDS = [
    encode_frame(image, fmt, cdr=cdr, frame_id="cam", stamp_ns=10)
    for cdr in (False, True)
    for image, fmt in (
        (IMG, "raw"),
        (np.dstack([IMG] * 3), "raw"),
        (IMG.astype(np.uint16) << 8, "raw"),
        (IMG, "png"),
        (IMG, "jpeg"),
    )
]


def check_frame(payload: bytes, encoding: str = RAW_ENCODING) -> None:
    try:
        frame = bounded("frames", decode_frame, payload, encoding, max_pixels=1 << 20)
    except CodecError as exc:
        assert exc.code.value in {"bad_frame", "unsupported_encoding", "too_large"}
        return
    img = frame.image
    assert img.dtype == np.uint8 and img.ndim in (2, 3) and img.flags.c_contiguous
    assert img.shape[0] * img.shape[1] <= 1 << 20 and (img.ndim == 2 or img.shape[2] == 3)


@FUZZ
@given(st.binary(max_size=256), st.sampled_from(FRAME_ENCODINGS))
def test_frames_random_bytes(payload, encoding):
    check_frame(payload, encoding)
    check_frame(b"\x00\x01\x00\x00" + payload, encoding)  # a CDR header, junk after it


@FUZZ
@given(st.sampled_from(FRAME_SEEDS).flatmap(lambda s: st.tuples(mutations(s[0]), st.just(s[1]))))
def test_frames_mutated(case):
    check_frame(*case)


RAW_FIELDS = st.fixed_dictionaries(
    {
        "width": st.one_of(st.integers(0, 40), st.sampled_from([100000, 2**32 - 1])),
        "height": st.one_of(st.integers(0, 40), st.sampled_from([100000, 2**32 - 1])),
        "step": st.one_of(st.integers(0, 200), st.sampled_from([2**32 - 1])),
        "encoding": st.sampled_from(
            [
                "mono8",
                "rgb8",
                "bgr8",
                "mono16",
                "16UC1",
                "yuv422",
                "yuyv",
                "bayer_rggb8",
                "bayer_gbrg16",
                "rgba16",
                "32FC1",
                "nv21",
                "",
            ]
        ),
        "data": st.binary(max_size=2048),
    }
)


@FUZZ
@given(RAW_FIELDS)
def test_frames_structured_raw(fields):
    check_frame(RawImage(**fields).SerializeToString())


def png_claiming(width: int, height: int) -> bytes:
    ihdr = struct.pack(">II", width, height) + bytes([8, 0, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + b"\0" * 4


def jpeg_claiming(width: int, height: int) -> bytes:
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, height, width, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + sof + b"\xff\xda" + bytes(16)


@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_header_claiming_100000_squared_is_refused_before_decoding(fmt):
    data = png_claiming(100000, 60000) if fmt == "png" else jpeg_claiming(65000, 60000)
    msg = CompressedImage(format=fmt, data=data).SerializeToString()
    with pytest.raises(CodecError, match="x60000, more than 67108864 pixels") as info:
        bounded("frames", decode_frame, msg, COMPRESSED_ENCODING)
    assert info.value.code.value == "too_large"
    raw = RawImage(width=100000, height=100000, encoding="mono8", step=100000, data=b"x")
    with pytest.raises(CodecError, match="100000x100000, more than"):
        bounded("frames", decode_frame, raw.SerializeToString())


@FUZZ
@given(
    st.sampled_from(["png", "jpeg", "jpg", "PNG", "webp", ""]),
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**16 - 1),
    st.binary(max_size=64),
)
def test_frames_compressed_headers(fmt, width, height, tail):
    if fmt.lower() == "png":
        data = png_claiming(width, height) + tail
    else:
        data = jpeg_claiming(width & 0xFFFF, height) + tail
    msg = CompressedImage(format=fmt, data=data).SerializeToString()
    check_frame(msg, COMPRESSED_ENCODING)


# Keypoints -------------------------------------------------------------------------------


class _Kps:
    def __init__(self, n: int) -> None:
        rng = np.random.default_rng(n)
        self.xy, self.bearings = rng.random((n, 2)), rng.random((n, 3))
        self.scores, self.truncated, self.image_size_hw = rng.random(n), n % 2 == 1, (9, 11)


KP_ENCODINGS = (KEYPOINTS_ENCODING, KEYPOINTS_CDR_ENCODING)
KP_SEEDS = [
    (
        encode_keypoints(
            keypoints_message(_Kps(n), frame_id="f" * n, sequence=n, settings={"threshold": 20}),
            family,
        )[0],
        encoding,
    )
    for n in (0, 1, 5)
    for family, encoding in (
        ("application/protobuf", KP_ENCODINGS[0]),
        ("application/cdr", KP_ENCODINGS[1]),
    )
]


def check_keypoints(payload: bytes, encoding: str) -> None:
    try:
        kps = bounded("keypoints", decode_keypoints, payload, encoding)
    except CodecError as exc:
        assert exc.code.value == "bad_keypoints"
        return
    n = len(kps)
    assert kps.xy.shape == (n, 2) and kps.bearings.shape == (n, 3) and kps.scores.shape == (n,)
    assert kps.scales.size in (0, n) and kps.angles.size in (0, n)
    assert kps.descriptors.size == 0 or kps.descriptors.shape[0] == n
    assert isinstance(kps.settings, dict) and isinstance(kps.frame_id, str)
    assert 24 * n <= len(payload)


@FUZZ
@given(st.binary(max_size=256), st.sampled_from(KP_ENCODINGS))
def test_keypoints_random_bytes(payload, encoding):
    check_keypoints(payload, encoding)
    check_keypoints(b"\x00\x01\x00\x00" + payload, encoding)


@FUZZ
@given(st.sampled_from(KP_SEEDS).flatmap(lambda s: st.tuples(mutations(s[0]), st.just(s[1]))))
def test_keypoints_mutated(case):
    check_keypoints(*case)


@FUZZ
@given(st.lists(st.integers(0, 2**32 - 1), min_size=4, max_size=4), st.binary(max_size=128))
def test_keypoints_cdr_counts(values, tail):
    """A CDR message whose string length and array counts claim up to 2^32 - 1 items."""
    fid_len, n_pos, n_bear, n_scores = values
    head = b"\x00\x01\x00\x00" + struct.pack("<iI", 0, 0) + struct.pack("<I", fid_len)
    body = struct.pack("<IIQ?xxx", 1, 1, 0, False) + struct.pack("<III", n_pos, n_bear, n_scores)
    check_keypoints(head + body + tail, KEYPOINTS_CDR_ENCODING)
    check_keypoints(head + b"f\0\0\0" + body + tail, KEYPOINTS_CDR_ENCODING)


@FUZZ
@given(st.binary(max_size=64))
def test_attachments(data):
    try:
        att = bounded("attachments", WireAttachment.decode, data)
    except CodecError as exc:
        assert exc.code.value == "bad_request" and len(data) < 24
        return
    assert att.encode() == data[:24]


@FUZZ
@given(st.one_of(st.binary(max_size=128), st.text(max_size=64).map(str.encode)))
def test_error_replies(payload):
    code, message = bounded("error replies", decode_error, payload)
    assert isinstance(code, str) and isinstance(message, str)


# Calibration files ---------------------------------------------------------------------------

HOSTILE_NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e300, -1e300, 1e-300, 2**63, -(2**63)]),
)
HOSTILE_VALUES = st.one_of(
    HOSTILE_NUMBERS,
    st.none(),
    st.text(max_size=8),
    st.lists(HOSTILE_NUMBERS, max_size=40),
    st.lists(st.lists(HOSTILE_NUMBERS, max_size=3), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
    st.booleans(),
)
PARAM_SEEDS = [
    {
        "type": "equidistant",
        "f": 76.4,
        "center_xy": [143.5, 127.5],
        "size_hw": [256, 288],
        "fov_deg": 180.0,
    },
    {
        "type": "ocamcalib",
        "pol": [-200.0, 0.0, 1e-3],
        "center_rc": [119.5, 159.5],
        "affine": [1.0, 0.0, 0.0],
        "size_hw": [240, 320],
    },
    {
        "type": "kannala_brandt",
        "fx": 100.0,
        "fy": 100.0,
        "cx": 160.0,
        "cy": 120.0,
        "k": [0.0, 0.0, 0.0, 0.0],
        "size_hw": [240, 320],
    },
    {
        "type": "double_sphere",
        "fx": 100.0,
        "fy": 100.0,
        "cx": 160.0,
        "cy": 120.0,
        "xi": -0.2,
        "alpha": 0.6,
        "size_hw": [240, 320],
    },
    {
        "type": "pinhole_radtan",
        "fx": 300.0,
        "fy": 300.0,
        "cx": 160.0,
        "cy": 120.0,
        "dist": [0.0, 0.0, 0.0, 0.0],
        "size_hw": [240, 320],
    },
]


def check_model_file(path: Path) -> None:
    try:
        model = bounded("calibration files", load_camera, path)
    except CalibrationError as exc:
        assert str(exc)  # a message, not an empty error
        return
    assert isinstance(model, CameraModel)
    h, w = model.size_hw
    assert 1 <= h <= 65535 and 1 <= w <= 65535
    assert math.isfinite(model.focal_px) and model.focal_px > 0
    b, ok = model.unproject(np.array([model.principal_point_xy]))
    assert not ok.all() or np.all(np.isfinite(b))


@FUZZ
@given(st.sampled_from(PARAM_SEEDS), st.data())
def test_calibration_json_hostile_fields(tmp_path, seed, data):
    params = dict(seed)
    key = data.draw(st.sampled_from(sorted(params)))
    params[key] = data.draw(HOSTILE_VALUES)
    path = tmp_path / "calib.json"
    path.write_text(json.dumps(params))  # NaN/Infinity as JSON's extensions, as a file may
    check_model_file(path)


OCAM_TEXT = (
    "#direct\n\n{pol}\n\n#inverse\n\n{inv}\n\n#center\n\n{center}\n\n#affine\n\n{affine}"
    "\n\n#size\n\n{size}\n"
)


def _ocam_line(values: list[float], count: bool) -> str:
    body = " ".join(repr(v) for v in values)
    return f"{len(values)} {body}" if count else body


@FUZZ
@given(
    st.lists(HOSTILE_NUMBERS, min_size=0, max_size=12),
    st.lists(HOSTILE_NUMBERS, min_size=0, max_size=12),
    st.lists(HOSTILE_NUMBERS, min_size=0, max_size=3),
    st.lists(HOSTILE_NUMBERS, min_size=0, max_size=4),
    st.lists(st.integers(-5, 10**6), min_size=0, max_size=3),
)
def test_calibration_ocam_text_hostile_numbers(tmp_path, pol, inv, center, affine, size):
    text = OCAM_TEXT.format(
        pol=_ocam_line(pol, True),
        inv=_ocam_line(inv, True),
        center=_ocam_line(center, False),
        affine=_ocam_line(affine, False),
        size=" ".join(map(str, size)),
    )
    path = tmp_path / "calib_results.txt"
    path.write_text(text)
    check_model_file(path)


@pytest.fixture(scope="module")
def calib_texts(tmp_path_factory):
    files = write_calibrations(tmp_path_factory.mktemp("seeds"))
    return [(p.suffix, p.read_bytes()) for p in files.values()]


@FUZZ
@given(st.data(), st.sampled_from([".txt", ".json", ".yaml"]))
def test_calibration_files_mutated_and_random(tmp_path, calib_texts, data, suffix):
    seed = data.draw(st.sampled_from(calib_texts))[1]
    raw = data.draw(st.one_of(mutations(seed), st.binary(max_size=256)))
    path = tmp_path / f"calib{suffix}"
    path.write_bytes(raw)
    check_model_file(path)


@pytest.mark.parametrize(
    ("pol", "match"),
    [
        ("3 nan 0 0.001", "non-finite"),
        ("3 -200 inf 0.001", "non-finite"),
        ("0", "at least 2 terms|direct polynomial"),
        ("3 200 0 0.001", "a0"),
        ("3 -1e300 0 1e300", "."),
    ],
)
def test_calibration_with_bad_coefficients_is_rejected_with_a_message(tmp_path, pol, match):
    text = OCAM_TEXT.format(
        pol=pol, inv="2 100 10", center="119.5 159.5", affine="1 0 0", size="240 320"
    )
    (tmp_path / "c.txt").write_text(text)
    with pytest.raises(CalibrationError, match=match) as info:
        load_camera(tmp_path / "c.txt")
    assert len(str(info.value)) > 10
    (tmp_path / "empty.txt").write_text("")
    with pytest.raises(CalibrationError, match="empty|no |not"):
        load_camera(tmp_path / "empty.txt")


# MCAP inputs -----------------------------------------------------------------------------

ROS_IMAGE = """std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def small_mcap(path: Path) -> bytes:
    """Six small image messages on four channel kinds, in 512-byte chunks."""
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=512)
        w.start()
        raw_s = w.register_schema(RAW_SCHEMA, "protobuf", RawImage.DESCRIPTOR.file.serialized_pb)
        cmp_s = w.register_schema(
            COMPRESSED_SCHEMA, "protobuf", CompressedImage.DESCRIPTOR.file.serialized_pb
        )
        json_s = w.register_schema(RAW_SCHEMA, "jsonschema", b"{}")
        raw_c = w.register_channel("/raw", "protobuf", raw_s)
        cmp_c = w.register_channel("/png", "protobuf", cmp_s)
        json_c = w.register_channel("/json", "json", json_s)
        for t in range(2):
            img = RawImage(width=16, height=12, encoding="mono8", step=16, data=IMG.tobytes())
            w.add_message(raw_c, t, img.SerializeToString(), t)
            png = CompressedImage(format="png", data=cv2.imencode(".png", IMG)[1].tobytes())
            w.add_message(cmp_c, t, png.SerializeToString(), t)
            obj = {
                "width": 16,
                "height": 12,
                "encoding": "mono8",
                "step": 16,
                "data": base64.b64encode(IMG.tobytes()).decode(),
                "frame_id": "j",
                "timestamp": {"sec": t, "nsec": 0},
            }
            w.add_message(json_c, t, json.dumps(obj).encode(), t)
        w.finish()
    ros = path.with_name("ros.mcap")
    with open(ros, "wb") as fh:
        rw = Ros2Writer(fh, chunk_size=256)
        schema = rw.register_msgdef("sensor_msgs/msg/Image", ROS_IMAGE)
        for t in range(2):
            msg = {
                "header": {"stamp": {"sec": t, "nanosec": 0}, "frame_id": "r"},
                "height": 12,
                "width": 16,
                "encoding": "mono8",
                "is_bigendian": 0,
                "step": 16,
                "data": IMG.tobytes(),
            }
            rw.write_message("/ros", schema, msg, log_time=t, publish_time=t)
        rw.finish()
    return path.read_bytes(), ros.read_bytes()


@pytest.fixture(scope="module")
def mcap_seeds(tmp_path_factory):
    return small_mcap(tmp_path_factory.mktemp("mcap") / "fox.mcap")


def check_mcap_bytes(path: Path, data: bytes) -> None:
    path.write_bytes(data)

    def read_all() -> list[Any]:
        return list(McapImageReader(path, include_raw=True))

    try:
        items = bounded("MCAP inputs", read_all)
    except McapInputError as exc:
        assert "not an MCAP file" in str(exc) or "cannot read" in str(exc)
        return
    for item in items:
        assert isinstance(item, (ImageMessage, RawMessage))
        if isinstance(item, ImageMessage):
            if item.skip_reason is None:
                assert item.image.dtype == np.uint8 and item.image.ndim in (2, 3)
            else:
                assert isinstance(item.skip_reason, str) and item.image is None


def test_mcap_seed_files_decode(tmp_path, mcap_seeds):
    for data, want in zip(mcap_seeds, (6, 2), strict=True):
        path = tmp_path / "seed.mcap"
        path.write_bytes(data)
        reader = McapImageReader(path)
        frames = [m for m in reader if isinstance(m, ImageMessage)]
        assert [m.skip_reason for m in frames] == [None] * want
        assert all(np.array_equal(m.image, IMG) for m in frames) and reader.report.complete


def test_mcap_every_truncation(tmp_path, mcap_seeds):
    for data in mcap_seeds:
        for cut in range(0, len(data), max(1, len(data) // 150)):
            check_mcap_bytes(tmp_path / "cut.mcap", data[:cut])


@FUZZ
@given(st.data())
def test_mcap_mutated(tmp_path, mcap_seeds, data):
    seed = data.draw(st.sampled_from(mcap_seeds))
    check_mcap_bytes(tmp_path / "m.mcap", data.draw(mutations(seed)))


@FUZZ
@given(st.binary(max_size=512))
def test_mcap_random_after_magic(tmp_path, payload):
    check_mcap_bytes(tmp_path / "r.mcap", b"\x89MCAP0\r\n" + payload)


def _rechunk(
    data: bytes, index: int, claimed: int, compression: str, crc: int | None, content_size: bool
) -> bytes:
    """``data`` (an MCAP file) with its ``index``-th chunk re-encoded: ``compression``
    (zstd with or without a content size), a claimed uncompressed size and CRC; the
    result has no summary (lengths changed), like a file whose writer died."""
    import io

    import lz4.frame
    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, DataEnd
    from mcap.stream_reader import StreamReader, get_chunk_data_stream

    recs = []
    for rec in StreamReader(io.BytesIO(data), emit_chunks=True).records:
        if isinstance(rec, DataEnd):
            break
        recs.append(rec)
    chunks = [i for i, r in enumerate(recs) if isinstance(r, Chunk)]
    at = chunks[index % len(chunks)]
    old = recs[at]
    stream, length = get_chunk_data_stream(old)
    plain = stream.read(length)
    if compression == "zstd":
        body = zstandard.ZstdCompressor(write_content_size=content_size).compress(plain)
    elif compression == "lz4":
        body = lz4.frame.compress(plain)
    else:
        body = plain
    recs[at] = Chunk(
        compression=compression,
        data=body,
        message_start_time=0,
        message_end_time=0,
        uncompressed_size=claimed,
        uncompressed_crc=old.uncompressed_crc if crc is None else crc,
    )
    b = RecordBuilder()
    for rec in recs:
        rec.write(b)
    return b"\x89MCAP0\r\n" + b.end()


CLAIMED_SIZES = st.one_of(
    st.sampled_from(
        [0, 1, 255, 1 << 20, (1 << 28) + 1, 1 << 31, 1 << 36, (1 << 63) - 1, (1 << 64) - 1]
    ),
    st.integers(0, 1 << 16),
)


@FUZZ
@given(st.data())
def test_mcap_chunk_headers_claiming_any_size(tmp_path, mcap_seeds, data):
    """Issue 17 item 3: a chunk's claimed uncompressed size (up to 2^64 - 1), compression
    and CRC are hostile; reading stays within ALLOC_LIMIT and never raises."""
    seed = data.draw(st.sampled_from(mcap_seeds))
    bad = _rechunk(
        seed,
        data.draw(st.integers(0, 20)),
        data.draw(CLAIMED_SIZES),
        data.draw(st.sampled_from(["zstd", "lz4", "", "brotli"])),
        data.draw(st.one_of(st.none(), st.integers(0, (1 << 32) - 1))),
        data.draw(st.booleans()),
    )
    TRIED["MCAP chunk headers"] += 1
    TRIED["MCAP inputs"] -= 1  # counted under its own name
    check_mcap_bytes(tmp_path / "c.mcap", bad)


# Config files ----------------------------------------------------------------------------

CONFIG_SEED = """device = "cpu"
stream_queue = 2
request_queue = 16
max_pixels = 67108864
instance = "gpu0"
cpu_fallback = true

[zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:7447"]
multicast_scouting = false
options = {{ "transport/shared_memory/enabled" = true }}

[detector]
threshold = 20
n = 9

[[cameras]]
id = "front"
calibration = "{calib}"
threshold = 25
"""
TOML_VALUES = st.one_of(
    st.integers(-(2**63), 2**63 - 1).map(str),
    st.sampled_from(["true", "nan", "inf", '""', "[]", "{}", '"cuda:9"', "1e999", '"../x"']),
    st.text(max_size=8).map(json.dumps),
)


def check_config(path: Path) -> None:
    try:
        cfg = bounded("config files", load_config, path)
    except ConfigError as exc:
        assert str(exc)
        return
    assert cfg.cameras and all(c.calibration.is_file() for c in cfg.cameras)
    assert cfg.stream_queue >= 1 and cfg.request_queue >= 1 and cfg.max_pixels >= 1


@pytest.fixture(scope="module")
def config_seed(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cfg")
    calib = write_calibrations(folder)["front"]
    return CONFIG_SEED.format(calib=calib)


@FUZZ
@given(st.data())
def test_config_files_hostile_values(tmp_path, config_seed, data):
    lines = config_seed.splitlines()
    value_lines = [i for i, line in enumerate(lines) if " = " in line]
    i = data.draw(st.sampled_from(value_lines))
    name = lines[i].split(" = ")[0]
    lines[i] = f"{name} = {data.draw(TOML_VALUES)}"
    if data.draw(st.booleans()):
        lines.insert(i, f"{data.draw(st.from_regex(r'[a-z_]{1,8}', fullmatch=True))} = 1")
    path = tmp_path / "service.toml"
    path.write_text("\n".join(lines) + "\n")
    check_config(path)


@FUZZ
@given(st.data())
def test_config_files_mutated_and_random(tmp_path, config_seed, data):
    raw = data.draw(st.one_of(mutations(config_seed.encode()), st.binary(max_size=256)))
    path = tmp_path / "service.toml"
    path.write_bytes(raw)
    check_config(path)


def test_png_chunk_claiming_2_gib_is_refused_before_opencv_sees_it():
    """Found by ``test_frames_mutated``: OpenCV allocated the claimed 2 GiB first."""
    ok, png = cv2.imencode(".png", IMG)
    bomb = png.tobytes()[:33] + struct.pack(">I4s", 1 << 31, b"IEND") + bytes(16)
    msg = CompressedImage(format="png", data=bomb).SerializeToString()
    with pytest.raises(CodecError, match="PNG chunk b'IEND' at byte 33 claims 2147483648 bytes"):
        bounded("frames", decode_frame, msg, COMPRESSED_ENCODING)
    with pytest.raises(ImageDecodeError, match="claims 2147483648 bytes") as info:
        decode_compressed_image(bomb, "png")[0]
    assert info.value.reason == "undecodable"
    with pytest.raises(ImageDecodeError, match="65000x60000, more than"):
        decode_compressed_image(jpeg_claiming(65000, 60000), "")[0]
