"""Damaged chunks: a bad CRC where the channels are defined, chunks that lie about their
size or really are huge. Every intact chunk is read, memory stays bounded.

Issue 17 items 2 and 3: before, one bad CRC in the first chunk lost every frame (channels
were learnt only from chunk records), and a zstd chunk claiming 2^36 bytes raised an
uncaught MemoryError.
"""

from __future__ import annotations

import base64
import io
import json
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
import zstandard
from mcap.records import Chunk, DataEnd
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from test_mcap_fixtures import PERIOD, T0, frames

from spherefast_service.mcap_input import MAX_CHUNK_BYTES, ImageMessage, McapImageReader

PER_CHUNK = 6
MAGIC = b"\x89MCAP0\r\n"


def _json_frame(img: np.ndarray) -> bytes:
    return json.dumps(
        {
            "width": img.shape[1],
            "height": img.shape[0],
            "encoding": "mono8",
            "step": img.shape[1],
            "frame_id": "cam",
            "data": base64.b64encode(img.tobytes()).decode(),
        }
    ).encode()


def write_chunked(path: Path, n: int = 60, *, compression=CompressionType.ZSTD) -> Path:
    """``n`` Foxglove JSON frames, :data:`PER_CHUNK` to a chunk; the schema and channel
    records are in the first chunk only (where mcap's writer puts them)."""
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=1 << 30, compression=compression)
        w.start()
        sid = w.register_schema("foxglove.RawImage", "jsonschema", b"{}")
        cid = w.register_channel("/cam/image", "json", sid)
        for i, img in enumerate(frames(n)):
            w.add_message(cid, T0 + i * PERIOD, _json_frame(img), T0 + i * PERIOD, i)
            if i % PER_CHUNK == PER_CHUNK - 1:
                w.flush()  # closes the chunk
        w.finish()
    return path


def records(path: Path) -> list:
    """Every top-level record of ``path`` (chunks unopened), up to DataEnd."""
    with open(path, "rb") as fh:
        out = []
        for rec in StreamReader(fh, emit_chunks=True).records:
            out.append(rec)
            if isinstance(rec, DataEnd):
                return out
    return out


def rewrite(path: Path, recs: list) -> Path:
    """A file of ``recs`` without a summary or footer (like a recorder that died)."""
    from mcap.data_stream import RecordBuilder

    b = RecordBuilder()
    for rec in recs:
        rec.write(b)
    path.write_bytes(MAGIC + b.end())
    return path


def read_frames(path: Path, **kw) -> tuple[list[ImageMessage], McapImageReader]:
    reader = McapImageReader(path, **kw)
    got = [m for m in reader if isinstance(m, ImageMessage)]
    return got, reader


def frame_indexes(msgs: list[ImageMessage]) -> list[int]:
    assert all(m.skip_reason is None for m in msgs)
    return [(m.log_time_ns - T0) // PERIOD for m in msgs]


def corrupt_first_chunk(data: bytearray, path: Path) -> None:
    """Flip a byte near the end of the first chunk (a message's data: the CRC fails)."""
    first = next(r for r in records(path) if isinstance(r, Chunk))
    start = data.find(first.data[:64])
    data[start + len(first.data) - 20] ^= 0x5A


# Item 2: the channels of a damaged first chunk -------------------------------------


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_bad_crc_in_the_first_chunk_loses_only_that_chunk(tmp_path, compression):
    src = write_chunked(tmp_path / "in.mcap", compression=compression)
    data = bytearray(src.read_bytes())
    corrupt_first_chunk(data, src)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    msgs, reader = read_frames(bad)
    # The summary's Channel record makes the other 9 chunks readable: 54 of 60.
    assert frame_indexes(msgs) == list(range(PER_CHUNK, 60))
    assert reader.report.complete and len(reader.report.skipped_chunks) == 1
    want = frames(60)
    for m in msgs:
        np.testing.assert_array_equal(m.image, want[(m.log_time_ns - T0) // PERIOD])


def test_bad_crc_in_the_first_chunk_of_a_file_without_summary(tmp_path):
    """No summary to fall back on: the definitions are read out of the damaged chunk."""
    src = write_chunked(tmp_path / "in.mcap", compression=CompressionType.NONE)
    data = bytearray(src.read_bytes())
    corrupt_first_chunk(data, src)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    cut = rewrite(tmp_path / "nosummary.mcap", records(bad)[:-1])  # stop before DataEnd
    msgs, reader = read_frames(cut)
    assert frame_indexes(msgs) == list(range(PER_CHUNK, 60))
    assert not reader.report.complete
    assert "CRC mismatch" in reader.report.skipped_chunks[0]
    assert "kept its 2 schema/channel record(s)" in reader.report.skipped_chunks[0]


# Item 3: chunk sizes bounded -------------------------------------------------------


def _lying_chunk(chunk: Chunk, claimed: int) -> Chunk:
    """``chunk`` (uncompressed) as zstd without a content size, claiming ``claimed`` bytes."""
    data = zstandard.ZstdCompressor(write_content_size=False).compress(chunk.data)
    return Chunk(
        compression="zstd",
        data=data,
        message_start_time=chunk.message_start_time,
        message_end_time=chunk.message_end_time,
        uncompressed_crc=chunk.uncompressed_crc,
        uncompressed_size=claimed,
    )


def test_chunk_claiming_2_to_the_36_bytes_is_skipped_not_allocated(tmp_path):
    src = write_chunked(tmp_path / "in.mcap", 18, compression=CompressionType.NONE)
    recs = records(src)
    first = next(i for i, r in enumerate(recs) if isinstance(r, Chunk))
    recs[first] = _lying_chunk(recs[first], 1 << 36)
    bad = rewrite(tmp_path / "liar.mcap", recs[:-1])
    tracemalloc.start()
    try:
        msgs, reader = read_frames(bad)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert frame_indexes(msgs) == list(range(PER_CHUNK, 18))
    assert (
        f"claims {1 << 36} bytes uncompressed, over the {MAX_CHUNK_BYTES}-byte limit"
        in (reader.report.skipped_chunks[0])
    )
    assert peak < 16 << 20


def _zero_message_chunk(size: int, claimed: int | None = None) -> Chunk:
    """One Message record on channel 1 with ``size`` zero bytes of data, zstd-compressed
    by streaming (the uncompressed chunk never exists in memory)."""
    head = (
        bytes([0x05])
        + (2 + 4 + 8 + 8 + size).to_bytes(8, "little")
        + (1).to_bytes(2, "little")
        + (0).to_bytes(4, "little")
        + (T0 + 99 * PERIOD).to_bytes(8, "little") * 2
    )
    comp = zstandard.ZstdCompressor().compressobj(size=len(head) + size)
    out, crc = [comp.compress(head)], zlib.crc32(head)
    zeros = bytes(1 << 20)
    for _ in range(size >> 20):
        out.append(comp.compress(zeros))
        crc = zlib.crc32(zeros, crc)
    out.append(comp.flush())
    return Chunk(
        compression="zstd",
        data=b"".join(out),
        message_start_time=T0,
        message_end_time=T0,
        uncompressed_crc=crc,
        uncompressed_size=len(head) + size if claimed is None else claimed,
    )


@pytest.mark.parametrize("claimed", [None, 1000], ids=["honest", "understated"])
def test_a_real_300_mib_chunk_costs_no_more_than_the_limit(tmp_path, claimed):
    """300 MiB of zeros compress to ~10 KB: read as it claims, it used to allocate it
    twice over (decompressed chunk, then the message's copy)."""
    src = write_chunked(tmp_path / "in.mcap", 12, compression=CompressionType.NONE)
    recs = records(src)
    last = max(i for i, r in enumerate(recs) if isinstance(r, Chunk))
    recs.insert(last, _zero_message_chunk(300 << 20, claimed))
    bomb = rewrite(tmp_path / "bomb.mcap", recs[:-1])
    assert bomb.stat().st_size < 200_000
    tracemalloc.start()
    try:
        msgs, reader = read_frames(bomb)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert frame_indexes(msgs) == list(range(12))
    assert len(reader.report.skipped_chunks) == 1
    why = reader.report.skipped_chunks[0]
    assert ("over the" in why) if claimed is None else ("more than the 1000 bytes" in why)
    assert peak < 16 << 20


def test_chunks_up_to_the_limit_are_read(tmp_path):
    src = write_chunked(tmp_path / "in.mcap", 12)
    biggest = max(r.uncompressed_size for r in records(src) if isinstance(r, Chunk))
    msgs, reader = read_frames(src, max_chunk_bytes=biggest)
    assert frame_indexes(msgs) == list(range(12)) and not reader.report.skipped_chunks
    msgs, reader = read_frames(src, max_chunk_bytes=biggest - 1)
    assert len(msgs) < 12 and "over the" in reader.report.skipped_chunks[0]


def test_unknown_compression_is_a_damaged_chunk(tmp_path):
    src = write_chunked(tmp_path / "in.mcap", 12, compression=CompressionType.NONE)
    recs = records(src)
    second = [i for i, r in enumerate(recs) if isinstance(r, Chunk)][1]
    c = recs[second]
    recs[second] = Chunk(
        compression="brotli",
        data=c.data,
        message_start_time=0,
        message_end_time=0,
        uncompressed_crc=0,
        uncompressed_size=c.uncompressed_size,
    )
    msgs, reader = read_frames(rewrite(tmp_path / "b.mcap", recs[:-1]))
    assert frame_indexes(msgs) == list(range(PER_CHUNK))
    assert "unknown compression 'brotli'" in reader.report.skipped_chunks[0]


def test_lz4_chunks_are_bounded_too(tmp_path):
    src = write_chunked(tmp_path / "in.mcap", 12, compression=CompressionType.LZ4)
    msgs, _ = read_frames(src)
    assert frame_indexes(msgs) == list(range(12))
    recs = records(src)
    first = next(i for i, r in enumerate(recs) if isinstance(r, Chunk))
    c = recs[first]
    recs[first] = Chunk(
        compression="lz4",
        data=c.data,
        message_start_time=0,
        message_end_time=0,
        uncompressed_crc=c.uncompressed_crc,
        uncompressed_size=100,
    )
    msgs, reader = read_frames(rewrite(tmp_path / "l.mcap", recs[:-1]))
    assert frame_indexes(msgs) == list(range(PER_CHUNK, 12))
    assert "more than the 100 bytes it claims" in reader.report.skipped_chunks[0]


def test_io_helpers_round_trip(tmp_path):
    """The rewrite helper itself: an unchanged record list reads back the same frames."""
    src = write_chunked(tmp_path / "in.mcap", 12)
    again = rewrite(tmp_path / "again.mcap", records(src)[:-1])
    assert frame_indexes(read_frames(again)[0]) == list(range(12))
    assert io.BytesIO(again.read_bytes()).read(8) == MAGIC
