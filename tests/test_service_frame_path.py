"""The frame's path without host copies: the frames codec views the pixels of a payload.

The reference here is the decoder as it was before (commit 086dbef): the protobuf message
and its ``data`` field each copied (``bytes(payload)``, the protobuf runtime's parse). The zero-copy decoder must give the same pixels, bit for bit, and the
same error codes, for every encoding the codec accepts; and it must only ever view
immutable ``bytes``, so that no decoded frame outlives a buffer its owner reuses.
"""

from __future__ import annotations

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from hypothesis import given, settings
from hypothesis import strategies as st
from test_service_raw_image import CASES, H, W, _rows

from spherefast_service.codec import (
    COMPRESSED_ENCODING,
    COMPRESSED_SCHEMA,
    RAW_ENCODING,
    RAW_SCHEMA,
    CodecError,
    ErrorCode,
    decode_compressed_image,
    decode_frame,
    decode_raw_image,
    encode_compressed_frame,
    encode_raw_frame,
)
from spherefast_service.codec.frames import decode_image_message
from spherefast_service.codec.protobuf_view import split_bytes_field

RNG = np.random.default_rng(13)
GRAY = RNG.integers(0, 256, (H, W), dtype=np.uint8)
BGR = RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)


def copying_decode(payload: bytes, encoding: str, max_pixels: int = 1 << 26) -> tuple:
    """The decoder before views (every step copies): (pixels, dtype, shape, metadata)."""
    schema, sequence = encoding.split(";")[1], 0
    message = bytes(payload)
    try:
        msg = (RawImage if schema == RAW_SCHEMA else CompressedImage).FromString(message)
    except DecodeError as exc:
        raise CodecError(ErrorCode.BAD_FRAME, f"does not parse: {exc}") from exc
    if schema == RAW_SCHEMA:
        image = decode_raw_image(
            msg.data,
            width=msg.width,
            height=msg.height,
            encoding=msg.encoding,
            step=msg.step,
            max_pixels=max_pixels,
        )
        encoding = msg.encoding
    else:
        image, encoding = decode_compressed_image(
            memoryview(msg.data), msg.format, max_pixels=max_pixels
        )
    meta = (msg.frame_id, sequence, msg.timestamp.ToNanoseconds(), schema, encoding)
    return image.tobytes(), image.dtype, image.shape, meta, message


def outcome(decode, payload: bytes, encoding: str = RAW_ENCODING, **kw) -> tuple:
    """What a decoder makes of ``payload``: its result, or the error code it raises."""
    try:
        if decode is copying_decode:
            return ("ok", *copying_decode(payload, encoding, **kw))
        f = decode_frame(payload, encoding, **kw)
        meta = (f.frame_id, f.sequence, f.stamp_ns, f.schema, f.encoding)
        return ("ok", f.image.tobytes(), f.image.dtype, f.image.shape, meta, bytes(f.message))
    except CodecError as exc:
        return ("error", exc.code)


def raw_message(encoding: str, pad: int, **fields) -> bytes:
    buffer = CASES[encoding][0]
    data, step = _rows(buffer, False, pad)
    msg = RawImage(width=W, height=H, encoding=encoding, step=step, data=data, **fields)
    msg.timestamp.FromNanoseconds(1_700_000_000_123_456_789)
    return msg.SerializeToString()


@pytest.mark.parametrize("encoding", sorted(CASES))
@pytest.mark.parametrize("pad", [0, 5])
def test_every_encoding_decodes_bit_for_bit_as_before(encoding, pad):
    payload = raw_message(encoding, pad, frame_id="cam/front")
    got, want = outcome(decode_frame, payload), outcome(copying_decode, payload)
    assert got[0] == "ok" and got == want


@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_compressed_frames_decode_as_before(fmt):
    payload = encode_compressed_frame(BGR, fmt, frame_id="c", stamp_ns=9)
    enc = COMPRESSED_ENCODING
    got, want = outcome(decode_frame, payload, enc), outcome(copying_decode, payload, enc)
    assert got[0] == "ok" and got == want


def _seeds() -> list[tuple[bytes, str]]:
    return [
        (raw_message("mono8", 0, frame_id="f"), RAW_ENCODING),
        (raw_message("bgr8", 3), RAW_ENCODING),
        (raw_message("mono16", 0), RAW_ENCODING),
        (encode_compressed_frame(GRAY, "png", frame_id="p", stamp_ns=5), COMPRESSED_ENCODING),
    ]


@settings(max_examples=400, deadline=None)
@given(
    st.integers(0, 3),
    st.lists(st.tuples(st.integers(16, 10_000), st.integers(0, 255)), max_size=4),
    st.integers(16, 10_000),
    st.binary(max_size=12),
)
def test_damaged_payloads_get_the_same_verdict_as_before(seed, flips, cut, tail):
    """Bytes flipped in the protobuf framing, truncation, junk fields appended."""
    seeded, encoding = _seeds()[seed]
    payload = bytearray(seeded)
    for pos, value in flips:
        payload[pos % len(payload)] = value
    payload = bytes(payload[: max(16, cut % (len(payload) + 1))]) + tail
    kw = {"max_pixels": 1 << 20}
    assert outcome(decode_frame, payload, encoding, **kw) == outcome(
        copying_decode, payload, encoding, **kw
    )


def test_a_repeated_data_field_is_read_as_the_runtime_reads_it():
    """Protobuf's rule: the last value of a non-repeated field wins; groups: the runtime."""
    first = RawImage(width=W, height=H, encoding="mono8", data=bytes(W * H)).SerializeToString()
    second = RawImage(data=GRAY.tobytes()).SerializeToString()
    group = bytes([0x5B, 0x08, 0x01, 0x5C])  # field 11 as a group (start, varint, end)
    for message in (first + second, first + group + second):
        payload = message
        assert outcome(decode_frame, payload) == outcome(copying_decode, payload)
        np.testing.assert_array_equal(decode_frame(payload).image, GRAY)
    assert split_bytes_field(memoryview(first + group), 6) is None  # handed to the runtime


def copying_encode(image: np.ndarray, **meta) -> bytes:
    """encode_raw_frame before: tobytes, the field, the serialised message."""
    enc = meta.pop("encoding")
    data = np.ascontiguousarray(image, dtype="<" + image.dtype.str[1:])
    msg = RawImage(
        frame_id=meta["frame_id"],
        width=image.shape[1],
        height=image.shape[0],
        encoding=enc,
        step=data.strides[0],
        data=data.tobytes(),
    )
    msg.timestamp.FromNanoseconds(meta["stamp_ns"])
    return msg.SerializeToString()


@pytest.mark.parametrize("encoding", sorted(CASES))
@pytest.mark.parametrize(
    "meta",
    [
        {"frame_id": "", "stamp_ns": 0},
        {"frame_id": "cam0/optical", "stamp_ns": 1_700_000_000_000_000_001},
    ],
)
def test_the_encoder_writes_the_runtimes_bytes_with_one_copy(encoding, meta):
    buffer = CASES[encoding][0]
    payload = encode_raw_frame(buffer, encoding=encoding, **meta)
    assert payload == copying_encode(buffer, encoding=encoding, **meta)


def test_a_large_frame_has_a_multi_byte_length_and_round_trips():
    image = RNG.integers(0, 256, (2048, 2048), dtype=np.uint8)
    payload = encode_raw_frame(image, frame_id="big", stamp_ns=2)
    assert payload == copying_encode(image, encoding="mono8", frame_id="big", stamp_ns=2)
    np.testing.assert_array_equal(decode_frame(payload).image, image)


# Views and ownership --------------------------------------------------------------


@pytest.mark.parametrize(("image", "encoding"), [(GRAY, "mono8"), (BGR, "bgr8")])
def test_packed_mono8_and_bgr8_are_views_of_the_payload_bytes(image, encoding):
    payload = encode_raw_frame(image, encoding=encoding)
    frame = decode_frame(payload)
    np.testing.assert_array_equal(frame.image, image)
    assert np.shares_memory(frame.image, np.frombuffer(payload, np.uint8))  # no copy
    assert not frame.image.flags.writeable and frame.image.flags.c_contiguous
    assert frame.message is payload  # the message bytes themselves, not a copy


@pytest.mark.parametrize("wrap", [bytearray, lambda b: memoryview(bytearray(b))])
def test_a_reusable_buffer_is_copied_once_and_never_aliased(wrap):
    buffer = wrap(encode_raw_frame(GRAY, frame_id="x"))
    frame = decode_frame(buffer)
    message = bytes(frame.message)
    buffer[:] = bytes(len(buffer))  # the owner reuses its buffer
    np.testing.assert_array_equal(frame.image, GRAY)
    assert bytes(frame.message) == message and frame.frame_id == "x"


def test_a_view_of_bytes_is_viewed_not_copied():
    payload = encode_raw_frame(GRAY)
    frame = decode_frame(memoryview(payload))
    assert np.shares_memory(frame.image, np.frombuffer(payload, np.uint8))


def test_an_mcap_record_decodes_without_a_copy():
    record = RawImage(
        frame_id="cam", width=W, height=H, encoding="mono8", step=W, data=GRAY.tobytes()
    ).SerializeToString()
    frame = decode_image_message(RAW_SCHEMA, record, sequence=4)
    np.testing.assert_array_equal(frame.image, GRAY)
    assert (frame.frame_id, frame.sequence) == ("cam", 4)
    assert np.shares_memory(frame.image, np.frombuffer(record, np.uint8))
    png = CompressedImage(format="png", data=bytes(8)).SerializeToString()
    with pytest.raises(CodecError, match="no PNG header"):
        decode_image_message(COMPRESSED_SCHEMA, png)
    with pytest.raises(CodecError, match="does not parse") as info:
        decode_image_message(RAW_SCHEMA, b"\xff\xff")
    assert info.value.code is ErrorCode.BAD_FRAME and info.value.reason == "bad-message"


def test_zenoh_shared_memory_offers_no_buffer_to_view():
    """Why the service copies a payload once (``to_bytes``) even over shared memory: in
    zenoh-python 1.10, ``ZBytes`` and ``ZShm`` export no buffer. If this starts failing,
    a shared-memory payload can be viewed: revisit ``CameraPipeline._prepare``."""
    import zenoh

    try:
        provider = zenoh.shm.ShmProvider.default_backend(1 << 16)
    except zenoh.ZError as exc:  # no shared memory on this machine
        pytest.skip(f"no Zenoh shared memory here: {exc}")
    shm = provider.alloc(4096)
    shm[0:4] = b"\x00\x01\x00\x00"
    payload = zenoh.ZBytes(shm)
    assert payload.as_shm() is not None and payload.to_bytes()[:4] == b"\x00\x01\x00\x00"
    for obj in (payload, payload.as_shm()):
        with pytest.raises(TypeError):
            memoryview(obj)
