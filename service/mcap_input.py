"""Image messages out of any MCAP file, damaged ones included.

The file is read front to back as a stream of records (``mcap.stream_reader``), so that a
file without a footer (a recorder that crashed), a chunk with a bad CRC or a file cut
mid-chunk still gives every message that is readable:

* the summary's Schema and Channel records, when the file has a readable summary, are
  known before the first chunk, so the messages of every intact chunk are read even when
  the chunk that defined their channel is damaged;
* a chunk whose CRC or compression is broken is skipped and counted, and reading goes on
  with the next record; Schema and Channel records that still parse out of it are kept
  (the summary's win), for files that have no summary;
* a chunk that claims, or turns out, to decompress to more than ``max_chunk_bytes``
  (:data:`MAX_CHUNK_BYTES`, 256 MiB) is skipped as damaged: decompression is streamed
  and stops at the limit, so a 200-byte file claiming 2^36 bytes, or a real 2 GiB chunk
  of zeros in a 65 KB file, costs no more than the limit;
* the first record that cannot be read (end of file, a length that runs past the end)
  stops reading; :attr:`McapImageReader.report` says where (byte offset) and why.

Messages are yielded in file order (the order the recorder wrote them), which is log-time
order for every recorder we know of; the offline pipeline does not need them sorted.

Image channels are recognised by schema name and message encoding (:data:`IMAGE_KINDS`):
ROS 2 ``sensor_msgs/msg/Image`` / ``CompressedImage`` (CDR, decoded by mcap-ros2-support),
``foxglove_msgs/msg/*Image`` (CDR) and Foxglove ``RawImage`` / ``CompressedImage``
(protobuf or JSON).
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import IO, Any, cast

import lz4.frame
import numpy as np
import zstandard
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage as PbCompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage as PbRawImage
from google.protobuf.message import DecodeError
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Message, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.summary import Summary
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from .codec import ImageDecodeError, decode_compressed_image, decode_raw_image
from .ros_images import (
    foxglove_json_to_array,
    ros_compressed_to_array,
    ros_image_to_array,
    ros_stamp_ns,
)

#: (schema name, message encoding) -> kind of image channel.
IMAGE_KINDS: dict[tuple[str, str], str] = {
    ("sensor_msgs/msg/Image", "cdr"): "ros2-raw",
    ("sensor_msgs/msg/CompressedImage", "cdr"): "ros2-compressed",
    ("foxglove_msgs/msg/RawImage", "cdr"): "ros2-foxglove-raw",
    ("foxglove_msgs/msg/CompressedImage", "cdr"): "ros2-foxglove-compressed",
    ("foxglove.RawImage", "protobuf"): "foxglove-raw-protobuf",
    ("foxglove.CompressedImage", "protobuf"): "foxglove-compressed-protobuf",
    ("foxglove.RawImage", "json"): "foxglove-raw-json",
    ("foxglove.CompressedImage", "json"): "foxglove-compressed-json",
}

#: Largest decompressed chunk read (declared or actual), bytes. A chunk is usually 1 MiB
#: (mcap's and rosbag2's defaults) or one large message; 256 MiB holds an uncompressed
#: 8K RGB frame twice over, and bounds what a corrupt or hostile chunk can allocate.
MAX_CHUNK_BYTES = 256 << 20
#: How much of a damaged chunk is read for the Schema and Channel records it starts with.
_DEFINITIONS_PREFIX = 1 << 20

# What a corrupt record can raise from inside mcap's record parsers and decompressors.
_CORRUPT = (
    McapError,
    CRCValidationError,
    zstandard.ZstdError,
    struct.error,
    ValueError,
    IndexError,
    UnicodeDecodeError,
    EOFError,
    OverflowError,  # a length of 2^64 - 1 handed to BytesIO.read
)
_DECODE_ERRORS = (
    McapError,
    DecodeError,
    struct.error,
    ValueError,
    IndexError,
    TypeError,
    AttributeError,
    UnicodeDecodeError,
    KeyError,
)

# image, stamp_ns, frame_id, (format, bytes) of a compressed image or None
Decoded = tuple[np.ndarray, int, str, "tuple[str, bytes] | None"]


class _ClampedReads:
    """A file whose ``read(n)`` never asks for more than the bytes left in it.

    mcap's record parsers read a record's string and byte fields straight from the file
    with the lengths the file claims, and CPython's buffered ``read(n)`` allocates ``n``
    bytes before reading: a corrupt field length of 2^32 allocated 4 GiB (2^63 raised
    OverflowError). Clamped, a short read ends in mcap's ``EndOfFile`` instead.
    """

    def __init__(self, fh: Any, size: int) -> None:
        self._fh, self._size = fh, size

    def read(self, n: int | None = -1) -> bytes:
        left = max(0, self._size - self._fh.tell())
        return self._fh.read(left if n is None or n < 0 else min(n, left))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fh, name)


class McapInputError(Exception):
    """The input cannot be read at all (missing, not an MCAP file)."""


class _DamagedChunk(Exception):
    """A chunk that is skipped: too large, unknown compression, bad size or CRC."""


def image_kind(schema_name: str, message_encoding: str) -> str | None:
    """The kind of image a channel carries, or None if it is not an image channel."""
    return IMAGE_KINDS.get((schema_name, message_encoding))


@dataclass(frozen=True)
class ImageTopic:
    """An image channel of a recording (from the file's summary)."""

    topic: str
    schema_name: str
    message_encoding: str
    message_count: int | None


@dataclass(frozen=True)
class ImageMessage:
    """One image message: decoded, or with the reason it could not be.

    Attributes:
        image: ``uint8`` ``[H, W]`` or ``[H, W, 3]`` BGR; None when ``skip_reason`` is set.
        stamp_ns: the image's own timestamp (header stamp), nanoseconds.
        skip_reason: a short key (see :class:`~spherefast_service.codec.ImageDecodeError`).
        record: the raw MCAP message (for copying it to the output unchanged).
        compressed: ``(format, bytes)`` of a compressed image as recorded (its format
            string as the message gives it), so it can be forwarded without re-encoding.
    """

    topic: str
    log_time_ns: int
    image: np.ndarray | None
    stamp_ns: int
    frame_id: str
    skip_reason: str | None
    detail: str
    schema: Schema | None
    channel: Channel
    record: Message
    compressed: tuple[str, bytes] | None = None


@dataclass(frozen=True)
class RawMessage:
    """A message of a non-image (or unselected) channel, passed through unchanged."""

    schema: Schema | None
    channel: Channel
    record: Message


@dataclass
class ReadReport:
    """What reading the input found; ``complete`` is False for damaged files."""

    messages: int = 0
    complete: bool = False
    stopped_at: int | None = None
    error: str | None = None
    skipped_chunks: list[str] = field(default_factory=list)
    topics_found: dict[str, str] = field(default_factory=dict)

    def describe(self) -> str:
        """One line for the summary: where reading stopped and why."""
        if self.complete and not self.skipped_chunks:
            return "input complete"
        parts = []
        if not self.complete:
            parts.append(f"input ends early at byte {self.stopped_at} ({self.error})")
        if self.skipped_chunks:
            parts.append(
                f"{len(self.skipped_chunks)} damaged chunk(s) skipped: "
                + "; ".join(self.skipped_chunks[:3])
            )
        return ", ".join(parts) + f"; {self.messages} messages recovered"


def check_mcap(path: str | os.PathLike[str]) -> int:
    """Raise :class:`McapInputError` unless ``path`` is a readable MCAP file; return its size."""
    try:
        with open(path, "rb") as fh:
            magic = fh.read(8)
            size = os.fstat(fh.fileno()).st_size
    except OSError as exc:
        raise McapInputError(f"cannot read {path}: {exc.strerror}") from exc
    if magic != b"\x89MCAP0\r\n":
        raise McapInputError(f"{path} is not an MCAP file (magic {magic[:8]!r})")
    return size


def read_summary(path: str | os.PathLike[str]) -> Summary | None:
    """The file's summary section, or None if it has none or it cannot be read."""
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            return make_reader(cast(IO[bytes], _ClampedReads(fh, size))).get_summary()
    except (*_CORRUPT, OSError):
        return None


def summary_image_topics(path: str | os.PathLike[str]) -> list[ImageTopic] | None:
    """Image topics listed in the file's summary, or None if it has no readable summary.

    A file without a footer (truncated, or a recorder that never finished) has no
    summary; its topics are then found while streaming (:attr:`ReadReport.topics_found`).
    """
    summary = read_summary(path)
    if summary is None:
        return None
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    found = []
    for ch in summary.channels.values():
        schema = summary.schemas.get(ch.schema_id)
        name = schema.name if schema else ""
        if image_kind(name, ch.message_encoding):
            count = counts.get(ch.id) if summary.statistics else None
            found.append(ImageTopic(ch.topic, name, ch.message_encoding, count))
    return sorted(found, key=lambda t: t.topic)


class McapImageReader:
    """Stream image messages (and optionally every other message) out of an MCAP file.

    Args:
        path: the input file; opened read-only.
        topics: image topics to decode; None means every image channel.
        include_raw: also yield :class:`RawMessage` for the other channels' messages.
        max_chunk_bytes: chunks that claim or decompress to more are skipped as damaged.

    After iteration, :attr:`report` says how much was read and where it stopped.

    Raises:
        McapInputError: from the constructor, if the file is missing or not an MCAP.

    Example:
        >>> reader = McapImageReader("recordings/fisheye_ros2.mcap")  # doctest: +SKIP
        >>> frames = [m for m in reader if isinstance(m, ImageMessage)]  # doctest: +SKIP
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        topics: Iterable[str] | None = None,
        include_raw: bool = False,
        max_chunk_bytes: int = MAX_CHUNK_BYTES,
    ) -> None:
        self.path = os.fspath(path)
        self._size = check_mcap(self.path)
        self.topics = None if topics is None else frozenset(topics)
        self.include_raw = include_raw
        self.max_chunk_bytes = int(max_chunk_bytes)
        self.report = ReadReport()
        self._ros2 = Ros2DecoderFactory()
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._decoders: dict[int, Callable[[bytes], Decoded] | None] = {}

    def __iter__(self) -> Iterator[ImageMessage | RawMessage]:
        summary = read_summary(self.path)
        if summary is not None:  # channels whose defining chunk may be the damaged one
            self._schemas.update(summary.schemas)
            self._channels.update(summary.channels)
        with open(self.path, "rb") as fh:
            # No record can be longer than the file: a corrupt length stops reading at
            # once instead of attempting a huge allocation.
            stream = StreamReader(
                cast(IO[bytes], _ClampedReads(fh, self._size)),
                emit_chunks=True,
                record_size_limit=self._size,
            )
            records = stream.records
            while True:
                offset = fh.tell()
                try:
                    record = next(records)
                except StopIteration:
                    self.report.complete = True
                    return
                except _CORRUPT as exc:
                    self._stop(offset, exc)
                    return
                if isinstance(record, Chunk):
                    try:
                        inner = self._chunk_records(record)
                    except (_DamagedChunk, *_CORRUPT) as exc:
                        self.report.skipped_chunks.append(f"byte {offset}: {_why(exc)}")
                        continue
                    for rec in inner:
                        yield from self._handle(rec)
                elif isinstance(record, Footer):
                    self.report.complete = True
                    return
                else:
                    yield from self._handle(record)

    def _chunk_records(self, chunk: Chunk) -> list[Any]:
        """The records of ``chunk``, decompressed within ``max_chunk_bytes``.

        Raises:
            _DamagedChunk: too large, unknown compression, a CRC mismatch or records that
                do not parse; its schema and channel records are kept first, when they
                can be read.
        """
        try:
            data = _decompress(chunk, self.max_chunk_bytes)
            crc = zlib.crc32(data)
            if chunk.uncompressed_crc not in (0, crc):
                raise _DamagedChunk(
                    f"CRC mismatch (0x{crc:08x}, the chunk says 0x{chunk.uncompressed_crc:08x})"
                )
            return list(_records_in(data))
        except (_DamagedChunk, *_CORRUPT) as exc:
            kept = self._keep_definitions(chunk)
            also = f"; kept its {kept} schema/channel record(s)" if kept else ""
            raise _DamagedChunk(_why(exc) + also) from None

    def _keep_definitions(self, chunk: Chunk) -> int:
        """Learn the Schema and Channel records at the start of a damaged chunk.

        Writers put a chunk's definitions before the messages that use them, so the first
        :data:`_DEFINITIONS_PREFIX` bytes are read, up to the damage. Definitions from the
        summary, or from an intact chunk later on, take precedence.
        """
        kept = 0
        try:
            data = _decompress(chunk, min(self.max_chunk_bytes, _DEFINITIONS_PREFIX), prefix=True)
            for rec in _records_in(data):
                if isinstance(rec, (Schema, Channel)):
                    table: dict[int, Any] = (
                        self._schemas if isinstance(rec, Schema) else self._channels
                    )
                    if rec.id not in table:
                        table[rec.id] = rec
                        kept += 1
        except (_DamagedChunk, *_CORRUPT):
            pass
        return kept

    def _stop(self, offset: int, exc: BaseException) -> None:
        self.report.stopped_at = offset
        self.report.error = _why(exc)

    def _handle(self, rec: Any) -> Iterator[ImageMessage | RawMessage]:
        if isinstance(rec, Schema):
            self._schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            self._channels[rec.id] = rec
        elif isinstance(rec, Message):
            channel = self._channels.get(rec.channel_id)
            if channel is None:  # its Channel record was in a lost chunk
                return
            self.report.messages += 1
            schema = self._schemas.get(channel.schema_id)
            kind = image_kind(schema.name if schema else "", channel.message_encoding)
            selected = kind is not None and (self.topics is None or channel.topic in self.topics)
            if selected:
                self.report.topics_found.setdefault(channel.topic, schema.name)  # type: ignore[union-attr]
                yield self._decode(schema, channel, rec)
            elif self.include_raw:
                yield RawMessage(schema, channel, rec)

    def _decode(self, schema: Schema | None, channel: Channel, rec: Message) -> ImageMessage:
        def result(
            image: np.ndarray | None,
            stamp: int,
            frame_id: str,
            reason: str | None,
            detail: str = "",
            compressed: tuple[str, bytes] | None = None,
        ) -> ImageMessage:
            return ImageMessage(
                channel.topic,
                rec.log_time,
                image,
                stamp,
                frame_id,
                reason,
                detail,
                schema,
                channel,
                rec,
                compressed,
            )

        if channel.id not in self._decoders:
            try:
                self._decoders[channel.id] = self._decoder_for(schema, channel)
            except Exception:  # a schema text mcap-ros2 cannot parse raises anything (NameError)
                self._decoders[channel.id] = None
        decoder = self._decoders[channel.id]
        if decoder is None:
            return result(
                None,
                rec.log_time,
                "",
                "unsupported-schema",
                f"cannot parse schema {schema.name if schema else '?'}",
            )
        try:
            image, stamp, frame_id, compressed = decoder(rec.data)
        except ImageDecodeError as exc:
            return result(None, rec.log_time, "", exc.reason, str(exc))
        except _DECODE_ERRORS as exc:
            return result(None, rec.log_time, "", "bad-message", _why(exc))
        return result(image, stamp, frame_id, None, "", compressed)

    def _decoder_for(
        self, schema: Schema | None, channel: Channel
    ) -> Callable[[bytes], Decoded] | None:
        assert schema is not None
        kind = image_kind(schema.name, channel.message_encoding)
        if kind is not None and kind.startswith("ros2"):
            cdr = self._ros2.decoder_for(channel.message_encoding, schema)
            if cdr is None:  # e.g. a ros2idl schema, which mcap-ros2-support cannot parse
                return None
            return _ROS2_DECODERS[kind](cdr)
        return _FOXGLOVE_DECODERS.get(kind or "")


def _decompress(chunk: Chunk, limit: int, *, prefix: bool = False) -> bytes:
    """A chunk's records, decompressed by streaming and never past ``limit`` bytes.

    With ``prefix``, the first ``limit`` bytes (or as many as decompress before the
    damage) and no size checks.

    Raises:
        _DamagedChunk: the chunk claims or yields more than ``limit`` (or than it claims),
            or uses a compression this reader does not know.
    """
    claimed = chunk.uncompressed_size
    if claimed > limit and not prefix:
        raise _DamagedChunk(
            f"chunk claims {claimed} bytes uncompressed, over the {limit}-byte limit"
        )
    want = limit if prefix else claimed + 1  # one byte more shows a chunk that lies
    if chunk.compression == "":
        data = chunk.data[:want]
    elif chunk.compression == "zstd":
        out: list[bytes] = []
        try:
            with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(chunk.data)) as src:
                while want > 0 and (piece := src.read(min(want, 1 << 20))):
                    out.append(piece)
                    want -= len(piece)
        except zstandard.ZstdError:
            if not prefix:
                raise
        data = b"".join(out)
    elif chunk.compression == "lz4":
        try:
            data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=want)
        except RuntimeError as exc:  # what python-lz4 raises for a corrupt frame
            raise _DamagedChunk(f"lz4: {exc}") from None
    else:
        raise _DamagedChunk(f"unknown compression {chunk.compression[:20]!r}")
    if len(data) > claimed and not prefix:
        raise _DamagedChunk(f"chunk decompresses to more than the {claimed} bytes it claims")
    return data


def _records_in(data: bytes) -> Iterator[Any]:
    """Schema, Channel and Message records of a decompressed chunk (others skipped).

    The same parse as ``mcap.stream_reader.breakup_chunk``, but as a generator over data
    already decompressed (and bounded), so a damaged chunk's definitions can be read up
    to the damage. ``BytesIO.read(n)`` never allocates more than what is left.
    """
    stream = ReadDataStream(io.BytesIO(data))
    while stream.count < len(data):
        opcode = stream.read1()
        length = stream.read8()
        if opcode == Opcode.CHANNEL:
            yield Channel.read(stream)
        elif opcode == Opcode.MESSAGE:
            yield Message.read(stream, length)
        elif opcode == Opcode.SCHEMA:
            yield Schema.read(stream)
        else:
            stream.read(length)


def _why(exc: BaseException) -> str:
    if isinstance(exc, EndOfFile):
        return "end of file inside a record"
    if isinstance(exc, InvalidMagic):
        return "bad magic"
    if isinstance(exc, _DamagedChunk):
        return str(exc)[:200]
    text = str(exc) or type(exc).__name__
    return f"{type(exc).__name__}: {text}"[:160]


def _ros2_raw(cdr: Callable[[bytes], Any]) -> Callable[[bytes], Decoded]:
    def decode(data: bytes) -> Decoded:
        msg = cdr(data)
        return ros_image_to_array(msg), ros_stamp_ns(msg.header), msg.header.frame_id, None

    return decode


def _ros2_compressed(cdr: Callable[[bytes], Any]) -> Callable[[bytes], Decoded]:
    def decode(data: bytes) -> Decoded:
        msg = cdr(data)
        img = ros_compressed_to_array(msg)
        return img, ros_stamp_ns(msg.header), msg.header.frame_id, (msg.format, bytes(msg.data))

    return decode


def _fgros_stamp(msg: Any) -> int:
    return int(msg.timestamp.sec) * 1_000_000_000 + int(msg.timestamp.nanosec)


def _ros2_fg_raw(cdr: Callable[[bytes], Any]) -> Callable[[bytes], Decoded]:
    def decode(data: bytes) -> Decoded:
        m = cdr(data)
        img = decode_raw_image(
            m.data, width=m.width, height=m.height, encoding=m.encoding, step=m.step
        )
        return img, _fgros_stamp(m), m.frame_id, None

    return decode


def _ros2_fg_compressed(cdr: Callable[[bytes], Any]) -> Callable[[bytes], Decoded]:
    def decode(data: bytes) -> Decoded:
        m = cdr(data)
        img = decode_compressed_image(m.data, m.format)[0]
        return img, _fgros_stamp(m), m.frame_id, (m.format, bytes(m.data))

    return decode


def _pb_stamp(msg: Any) -> int:
    return int(msg.timestamp.seconds) * 1_000_000_000 + int(msg.timestamp.nanos)


def _pb_raw(data: bytes) -> Decoded:
    m = PbRawImage.FromString(data)
    img = decode_raw_image(m.data, width=m.width, height=m.height, encoding=m.encoding, step=m.step)
    return img, _pb_stamp(m), m.frame_id, None


def _pb_compressed(data: bytes) -> Decoded:
    m = PbCompressedImage.FromString(data)
    return (
        decode_compressed_image(m.data, m.format)[0],
        _pb_stamp(m),
        m.frame_id,
        (m.format, m.data),
    )


def _json_decoder(schema_name: str) -> Callable[[bytes], Decoded]:
    def decode(data: bytes) -> Decoded:
        obj = json.loads(data)
        if not isinstance(obj, dict):
            raise ImageDecodeError("bad-message", f"{schema_name} JSON is not an object")
        return foxglove_json_to_array(obj, schema_name)

    return decode


_ROS2_DECODERS = {
    "ros2-raw": _ros2_raw,
    "ros2-compressed": _ros2_compressed,
    "ros2-foxglove-raw": _ros2_fg_raw,
    "ros2-foxglove-compressed": _ros2_fg_compressed,
}
_FOXGLOVE_DECODERS: dict[str, Callable[[bytes], Decoded]] = {
    "foxglove-raw-protobuf": _pb_raw,
    "foxglove-compressed-protobuf": _pb_compressed,
    "foxglove-raw-json": _json_decoder("foxglove.RawImage"),
    "foxglove-compressed-json": _json_decoder("foxglove.CompressedImage"),
}
