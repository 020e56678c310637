"""Error codes of the wire protocol, the codec exception and the error-reply payload."""

from __future__ import annotations

import enum
import json


class ErrorCode(str, enum.Enum):
    """Machine-readable error codes carried by error replies and :class:`CodecError`."""

    BAD_FRAME = "bad_frame"
    UNSUPPORTED_ENCODING = "unsupported_encoding"
    TOO_LARGE = "too_large"
    BAD_KEYPOINTS = "bad_keypoints"
    BAD_REQUEST = "bad_request"
    UNKNOWN_CAMERA = "unknown_camera"
    SIZE_MISMATCH = "size_mismatch"
    BUSY = "busy"
    SHUTTING_DOWN = "shutting_down"
    INTERNAL = "internal"


class CodecError(ValueError):
    """A payload that cannot be encoded or decoded.

    Attributes:
        code: the :class:`ErrorCode` an error reply should carry.
        message: a human-readable explanation naming the offending values.
    """

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(f"{code.value}: {message}")
        self.code = code
        self.message = message


class ImageDecodeError(CodecError):
    """An image (raw or compressed) that cannot be turned into an array.

    Attributes:
        reason: a short, stable key for counting skipped messages: ``"unknown-encoding"``,
            ``"unknown-format"``, ``"bad-size"``, ``"too-large"``, ``"undecodable"`` or
            ``"bad-message"``.
        code: the wire's :class:`ErrorCode` for it (``unsupported_encoding`` for an
            unknown encoding or format, ``too_large``, else ``bad_frame``).
    """

    _CODES = {
        "unknown-encoding": ErrorCode.UNSUPPORTED_ENCODING,
        "unknown-format": ErrorCode.UNSUPPORTED_ENCODING,
        "too-large": ErrorCode.TOO_LARGE,
    }

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(self._CODES.get(reason, ErrorCode.BAD_FRAME), message)
        self.reason = reason


def encode_error(code: ErrorCode, message: str) -> bytes:
    """The payload of an error reply: ``{"code": "...", "message": "..."}`` (UTF-8 JSON)."""
    return json.dumps({"code": ErrorCode(code).value, "message": message}).encode()


def decode_error(payload: bytes) -> tuple[str, str]:
    """``(code, message)`` of an error reply; foreign payloads give code ``"unknown"``."""
    text = bytes(payload).decode(errors="replace")
    try:
        obj = json.loads(text)
        return str(obj["code"]), str(obj.get("message", ""))
    except (ValueError, KeyError, TypeError):
        return "unknown", text
