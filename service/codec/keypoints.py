"""Keypoints codec: ``SFKP``, a little-endian header, metadata, then N x 6 float32.

The layout is documented byte by byte in docs/wire-format.md#keypoints.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import CodecError, ErrorCode

KEYPOINTS_MAGIC = b"SFKP"
KEYPOINTS_VERSION = 1
# magic, version, flags, count, width, height, sequence, stamp_ns, 4 x timing (us),
# frame_id length, reserved, settings length, data offset
_KP_HEADER = struct.Struct("<4sHHIIIQqIIIIHHII")
KEYPOINT_FIELDS = ("x", "y", "bx", "by", "bz", "score")
TIMING_FIELDS = ("queue_s", "decode_s", "detect_s", "total_s")
_FLAG_TRUNCATED = 1


@dataclass(frozen=True, eq=False)
class KeypointsMessage:
    """Decoded keypoints of one frame (the same fields as ``spherefast_warp.Keypoints``).

    Attributes:
        xy: ``[N, 2]`` float32 pixels, x = column, y = row.
        bearings: ``[N, 3]`` float32 unit vectors, OpenCV camera frame.
        scores: ``[N]`` float32 corner scores.
        truncated: True if the detector found more than ``max_keypoints`` corners.
        image_size_hw: (height, width) of the frame in pixels.
        frame_id, sequence, stamp_ns: echoed from the frame.
        settings: the detector settings used for this frame.
        timing: service-side durations in seconds, keys :data:`TIMING_FIELDS`.
    """

    xy: np.ndarray = field(repr=False)
    bearings: np.ndarray = field(repr=False)
    scores: np.ndarray = field(repr=False)
    truncated: bool
    image_size_hw: tuple[int, int]
    frame_id: str
    sequence: int
    stamp_ns: int
    settings: dict[str, Any]
    timing: dict[str, float]

    def __len__(self) -> int:
        return int(self.scores.shape[0])


def encode_keypoints(
    kps: Any,
    *,
    frame_id: str = "",
    sequence: int = 0,
    stamp_ns: int = 0,
    settings: Mapping[str, Any] | None = None,
    timing: Mapping[str, float] | None = None,
) -> bytes:
    """Serialise detector output (``spherefast_warp.Keypoints`` or a look-alike).

    Args:
        kps: anything with ``xy [N, 2]``, ``bearings [N, 3]``, ``scores [N]``,
            ``truncated`` and ``image_size_hw``.
        frame_id, sequence, stamp_ns: echoed from the frame.
        settings: JSON-serialisable detector settings (``SphereFast.settings``).
        timing: durations in seconds, keys among :data:`TIMING_FIELDS` (missing = 0).

    Raises:
        CodecError: ``bad_keypoints`` for inconsistent shapes, unknown timing keys or
            values that do not fit the header.

    Example:
        >>> from types import SimpleNamespace as NS
        >>> kps = NS(xy=np.zeros((1, 2)), bearings=np.zeros((1, 3)), scores=np.ones(1),
        ...          truncated=False, image_size_hw=(4, 5))
        >>> decode_keypoints(encode_keypoints(kps, sequence=3)).sequence
        3
    """
    xy = np.asarray(kps.xy, np.float32).reshape(-1, 2)
    bearings = np.asarray(kps.bearings, np.float32).reshape(-1, 3)
    scores = np.asarray(kps.scores, np.float32).reshape(-1)
    n = scores.shape[0]
    if xy.shape[0] != n or bearings.shape[0] != n:
        raise CodecError(
            ErrorCode.BAD_KEYPOINTS,
            f"{xy.shape[0]} pixels, {bearings.shape[0]} bearings and {n} scores differ",
        )
    timing = dict(timing or {})
    unknown = set(timing) - set(TIMING_FIELDS)
    if unknown:
        raise CodecError(ErrorCode.BAD_KEYPOINTS, f"unknown timing keys {sorted(unknown)}")
    micros = [min(max(int(round(timing.get(k, 0.0) * 1e6)), 0), 0xFFFFFFFF) for k in TIMING_FIELDS]
    fid = frame_id.encode()
    settings_json = json.dumps(dict(settings or {}), sort_keys=True, default=_json_default).encode()
    if len(fid) > 0xFFFF:
        raise CodecError(ErrorCode.BAD_KEYPOINTS, f"frame_id is {len(fid)} bytes, at most 65535")
    offset = _KP_HEADER.size + len(fid) + len(settings_json)
    pad = -offset % 4
    height, width = (int(v) for v in kps.image_size_hw)
    try:
        header = _KP_HEADER.pack(
            KEYPOINTS_MAGIC,
            KEYPOINTS_VERSION,
            _FLAG_TRUNCATED if kps.truncated else 0,
            n,
            width,
            height,
            sequence,
            stamp_ns,
            *micros,
            len(fid),
            0,
            len(settings_json),
            offset + pad,
        )
    except struct.error as exc:
        raise CodecError(ErrorCode.BAD_KEYPOINTS, f"header field out of range: {exc}") from exc
    table = np.concatenate([xy, bearings, scores[:, None]], axis=1).astype("<f4")
    return b"".join([header, fid, settings_json, b"\0" * pad, table.tobytes()])


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def decode_keypoints(payload: bytes) -> KeypointsMessage:
    """Decode a keypoints payload (see :func:`encode_keypoints`).

    Raises:
        CodecError: ``bad_keypoints`` for a wrong magic, an unknown version or any length
            that does not add up.
    """
    payload = bytes(payload)
    if len(payload) < _KP_HEADER.size:
        raise CodecError(
            ErrorCode.BAD_KEYPOINTS, f"keypoints payload is {len(payload)} bytes, too short"
        )
    (
        magic,
        version,
        flags,
        n,
        width,
        height,
        sequence,
        stamp_ns,
        *micros,
        fid_len,
        _,
        settings_len,
        offset,
    ) = _KP_HEADER.unpack_from(payload)
    if magic != KEYPOINTS_MAGIC:
        raise CodecError(ErrorCode.BAD_KEYPOINTS, f"keypoints magic is {magic!r}")
    if version != KEYPOINTS_VERSION:
        raise CodecError(
            ErrorCode.BAD_KEYPOINTS,
            f"keypoints version {version}, this build reads {KEYPOINTS_VERSION}",
        )
    meta_end = _KP_HEADER.size + fid_len + settings_len
    expected = offset + n * 4 * len(KEYPOINT_FIELDS)
    if offset < meta_end or offset % 4 or len(payload) != expected:
        raise CodecError(
            ErrorCode.BAD_KEYPOINTS,
            f"payload is {len(payload)} bytes, header says {expected} ({n} keypoints at {offset})",
        )
    try:
        frame_id = payload[_KP_HEADER.size : _KP_HEADER.size + fid_len].decode()
        settings = json.loads(payload[_KP_HEADER.size + fid_len : meta_end] or b"{}")
    except (UnicodeDecodeError, ValueError) as exc:
        raise CodecError(ErrorCode.BAD_KEYPOINTS, f"keypoints metadata is corrupt: {exc}") from exc
    table = np.frombuffer(payload, "<f4", count=n * len(KEYPOINT_FIELDS), offset=offset)
    table = table.reshape(n, len(KEYPOINT_FIELDS)).astype(np.float32)
    return KeypointsMessage(
        xy=np.ascontiguousarray(table[:, 0:2]),
        bearings=np.ascontiguousarray(table[:, 2:5]),
        scores=np.ascontiguousarray(table[:, 5]),
        truncated=bool(flags & _FLAG_TRUNCATED),
        image_size_hw=(height, width),
        frame_id=frame_id,
        sequence=sequence,
        stamp_ns=stamp_ns,
        settings=settings if isinstance(settings, dict) else {},
        timing={k: v / 1e6 for k, v in zip(TIMING_FIELDS, micros, strict=True)},
    )
