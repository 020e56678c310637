"""CDR as ROS 2 serialises messages: a small reader and writer, arrays through NumPy.

A ROS 2 serialised message (what rmw_zenoh puts in a Zenoh payload and rosbag2 in an MCAP
``cdr`` channel) is an RTPS serialized payload: a 4-byte encapsulation header, here
``00 01 00 00`` (CDR, little-endian, no options), then the fields in definition order in
classic CDR (XCDR1): every primitive aligned to its own size (8 for 64-bit values)
counted from the end of the header, ``bool`` one byte, ``string`` a uint32 length that
counts its terminating NUL, the UTF-8 bytes and the NUL; a sequence a uint32 count and
its elements, a fixed array its elements only; nested messages inline.

Readers check every length against what is left before they allocate, and raise
:class:`CdrError`; callers turn it into their own error code.

References:
    OMG DDS-XTypes 1.3, section 7.4 (data representation, XCDR1); DDSI-RTPS 2.5,
    section 10 (serialized payload, encapsulation identifiers: CDR_BE 0x0000, CDR_LE
    0x0001); the MCAP registry's ``cdr`` message encoding (mcap.dev/spec/registry).
"""

from __future__ import annotations

import struct

import numpy as np

#: The encapsulation header this writer emits and the reader accepts: CDR_LE, no options.
CDR_LE_HEADER = b"\x00\x01\x00\x00"
_HEADER = 4


class CdrError(ValueError):
    """Bytes that are not the CDR serialisation the reader expects."""


class CdrWriter:
    """Append fields to a little-endian CDR payload (header included).

    Example:
        >>> w = CdrWriter()
        >>> w.uint8(1); w.uint32(7); w.string("ab")
        >>> w.getvalue().hex()
        '00010000010000000700000003000000616200'
    """

    def __init__(self) -> None:
        self._buf = bytearray(CDR_LE_HEADER)

    def _align(self, size: int) -> None:
        self._buf += b"\0" * (-(len(self._buf) - _HEADER) % size)

    def _put(self, fmt: str, value: float | int) -> None:
        size = struct.calcsize(fmt)
        self._align(size)
        self._buf += struct.pack(fmt, value)

    def boolean(self, value: bool) -> None:
        self._buf.append(1 if value else 0)

    def uint8(self, value: int) -> None:
        self._buf.append(value)

    def int32(self, value: int) -> None:
        self._put("<i", value)

    def uint32(self, value: int) -> None:
        self._put("<I", value)

    def uint64(self, value: int) -> None:
        self._put("<Q", value)

    def float32(self, value: float) -> None:
        self._put("<f", value)

    def float64(self, value: float) -> None:
        self._put("<d", value)

    def string(self, value: str) -> None:
        data = value.encode()
        self.uint32(len(data) + 1)
        self._buf += data + b"\0"

    def array(self, values: np.ndarray, dtype: str, *, sequence: bool = True) -> None:
        """A sequence (count first) or, with ``sequence=False``, a fixed array of primitives.

        ``dtype`` is the little-endian NumPy type of the elements (``"<f4"``, ``"u1"``, ...).
        """
        arr = np.ascontiguousarray(values, dtype=dtype)
        if sequence:
            self.uint32(arr.size)
        if arr.size:
            self._align(arr.dtype.alignment)
            self._buf += arr.tobytes()

    def raw(self, data: bytes, align: int) -> None:
        """Bytes already laid out as CDR elements (e.g. a NumPy structured array), aligned."""
        if data:
            self._align(align)
            self._buf += data

    def time(self, stamp_ns: int) -> None:
        """A ``builtin_interfaces/Time`` (``int32 sec``, ``uint32 nanosec``) from nanoseconds."""
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        self.int32(sec)
        self.uint32(nsec)

    def header(self, stamp_ns: int, frame_id: str) -> None:
        """A ``std_msgs/Header``: the stamp, then ``frame_id``."""
        self.time(stamp_ns)
        self.string(frame_id)

    def getvalue(self) -> bytes:
        return bytes(self._buf)


class CdrReader:
    """Read fields from a CDR payload in order.

    Raises:
        CdrError: from the constructor for a payload shorter than its header or not
            CDR_LE; from any read that would run past the end.

    Example:
        >>> r = CdrReader(bytes.fromhex("00010000010000000700000003000000616200"))
        >>> r.uint8(), r.uint32(), r.string()
        (1, 7, 'ab')
    """

    def __init__(self, data: bytes | bytearray | memoryview) -> None:
        self._data = memoryview(data).cast("B")
        if len(self._data) < _HEADER:
            raise CdrError(f"CDR payload is {len(self._data)} bytes, shorter than its header")
        head = bytes(self._data[:_HEADER])
        if head[:2] != CDR_LE_HEADER[:2]:
            raise CdrError(f"encapsulation {head[:2].hex()} is not CDR little-endian (0001)")
        self._pos = _HEADER

    @property
    def remaining(self) -> int:
        return len(self._data) - self._pos

    def _align(self, size: int) -> None:
        self._pos += -(self._pos - _HEADER) % size

    def _take(self, n: int, what: str) -> memoryview:
        if n < 0 or self._pos + n > len(self._data):
            raise CdrError(
                f"{what} needs {n} bytes at offset {self._pos}, "
                f"{max(len(self._data) - self._pos, 0)} left"
            )
        out = self._data[self._pos : self._pos + n]
        self._pos += n
        return out

    def _get(self, fmt: str, what: str) -> int | float:
        size = struct.calcsize(fmt)
        self._align(size)
        return struct.unpack(fmt, self._take(size, what))[0]

    def boolean(self) -> bool:
        return self._take(1, "bool")[0] != 0

    def uint8(self) -> int:
        return self._take(1, "uint8")[0]

    def int32(self) -> int:
        return int(self._get("<i", "int32"))

    def uint32(self) -> int:
        return int(self._get("<I", "uint32"))

    def uint64(self) -> int:
        return int(self._get("<Q", "uint64"))

    def float32(self) -> float:
        return float(self._get("<f", "float32"))

    def float64(self) -> float:
        return float(self._get("<d", "float64"))

    def string(self) -> str:
        n = self.uint32()
        if n == 0:  # some writers send an empty string as length 0
            return ""
        data = bytes(self._take(n, "string"))
        if data[-1:] != b"\0":
            raise CdrError("string is not NUL-terminated")
        try:
            return data[:-1].decode()
        except UnicodeDecodeError as exc:
            raise CdrError(f"string is not UTF-8: {exc}") from exc

    def array(self, dtype: str, count: int | None = None) -> np.ndarray:
        """A sequence (``count=None``: read its count) or fixed array of primitives (a copy)."""
        n = self.uint32() if count is None else count
        dt = np.dtype(dtype)
        if n == 0:
            return np.empty(0, dt)
        self._align(dt.alignment)
        return np.frombuffer(self._take(n * dt.itemsize, f"{n} x {dt}"), dt).copy()

    def bytes_view(self) -> memoryview:
        """A ``uint8[]`` sequence without copying (a view into the payload)."""
        return self._take(self.uint32(), "uint8[]")

    def time(self) -> int:
        """A ``builtin_interfaces/Time`` as nanoseconds."""
        sec = self.int32()
        return sec * 1_000_000_000 + self.uint32()

    def header(self) -> tuple[int, str]:
        """A ``std_msgs/Header``: ``(stamp_ns, frame_id)``."""
        stamp = self.time()
        return stamp, self.string()
