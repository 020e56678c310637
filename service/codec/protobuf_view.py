"""Zero-copy access to one ``bytes`` field of a serialised protobuf message.

Parsing a ``foxglove.RawImage`` with the protobuf runtime copies its ``data`` field (the
pixels) into a new ``bytes`` object: 0.3 MB at 640x480, 4 MB at 2048x2048, per frame. The
frame codec instead walks the message's top-level fields on the wire (protobuf encoding:
``key = field_number << 3 | wire_type`` as a varint, then a varint, 8 bytes, a
varint-prefixed length or 4 bytes), views the last value of the pixels' field in place
and lets the runtime parse only the rest (a few dozen bytes of sizes, strings and the
timestamp), so every small field keeps the runtime's validation.

Only well-formed framing of the four wire types in use is walked; anything else (groups,
reserved wire types, over-long varints, a length past the end) returns None, and the
caller hands the whole message to the runtime, whose verdict is then the same as before.
"""

from __future__ import annotations

_LEN = 2  # wire type of bytes, strings and embedded messages
_FIXED = {1: 8, 5: 4}  # wire type -> fixed size in bytes


def _varint(buf: memoryview, pos: int) -> tuple[int, int] | None:
    """(value, next position), or None if truncated or longer than 10 bytes."""
    value = shift = 0
    for i in range(pos, min(pos + 10, len(buf))):
        byte = buf[i]
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, i + 1
        shift += 7
    return None


def split_bytes_field(message: memoryview, number: int) -> tuple[bytes, memoryview] | None:
    """Separate field ``number`` (wire type 2) from the rest of ``message``.

    Args:
        message: a serialised protobuf message (a view; nothing is copied from it but
            the other fields).
        number: the field number of a ``bytes`` field.

    Returns:
        ``(rest, value)``: the message's bytes without any occurrence of the field (itself
        a valid message with every other field, in order) and a view of the field's last
        value (protobuf's rule for a repeated scalar field: the last one wins), empty if
        absent. None if the framing is not plainly well-formed (see the module docstring).

    Example:
        >>> rest, value = split_bytes_field(memoryview(bytes([16, 5, 50, 2, 170, 187])), 6)
        >>> list(rest), list(value)  # field 2 = 5 kept; field 6 = b"\\xaa\\xbb" viewed
        ([16, 5], [170, 187])
    """
    pieces: list[memoryview] = []
    value = message[0:0]
    kept_from = pos = 0
    end = len(message)
    while pos < end:
        start = pos
        key = _varint(message, pos)
        if key is None:
            return None
        tag, pos = key
        wire = tag & 7
        if wire == 0:
            skipped = _varint(message, pos)
            if skipped is None:
                return None
            pos = skipped[1]
        elif wire == _LEN:
            length = _varint(message, pos)
            if length is None or length[0] > end - length[1]:
                return None
            value_at, pos = length[1], length[1] + length[0]
            if tag >> 3 == number:
                pieces.append(message[kept_from:start])
                value, kept_from = message[value_at:pos], pos
        elif wire in _FIXED:
            pos += _FIXED[wire]
            if pos > end:
                return None
        else:  # groups (3, 4; deprecated) and the reserved wire types 6, 7
            return None
    pieces.append(message[kept_from:])
    return b"".join(pieces), value
