"""Write the golden wire vectors: one committed file per message a client must read or write.

    .venv/bin/python tools/make_wire_vectors.py            # (re)write tests/golden/wire/
    .venv/bin/python tools/make_wire_vectors.py --check    # exit 1 if a vector would change

Each vector is the exact bytes spherefast puts on the wire (or into an MCAP channel) for
one fixed, made-up detection of three corners on a 4 x 3 image; ``vectors.json`` lists,
per file, what it is (type, encoding, key expression), its SHA-256 and the values a
decoder must find in it. A client in another language decodes every file and compares
with ``vectors.json``, and encodes the values and compares with the bytes (docs/wire-format.md
explains each layout). tests/test_wire_vectors.py does the same with this project's
decoders and with independent ones (rosbags, the protoc-generated classes).

Changing a vector is changing the wire: do it on purpose, with the version rules of
docs/wire-format.md#versions, and say so in the commit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

from spherefast_service.codec import (
    KEYPOINTS_CDR_ENCODING,
    KEYPOINTS_ENCODING,
    RAW_ENCODING,
    ROS_RAW_ENCODING,
    WireAttachment,
)
from spherefast_service.codec.messages import (
    RosImage,
    annotations_proto,
    encode_annotations_cdr,
    encode_image_cdr,
    encode_keypoints_cdr,
    encode_keypoints_proto,
    keypoints_message,
)
from spherefast_service.keys import key
from spherefast_service.msgs import (
    ANNOTATIONS_PROTO,
    ANNOTATIONS_TYPE,
    IMAGE_TYPE,
    KEYPOINTS_PROTO,
    KEYPOINTS_TYPE,
    type_hash,
)
from spherefast_service.ros2_zenoh import Attachment, topic_key

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "tests" / "golden" / "wire"

# The detection every vector carries: values exactly representable in float32.
STAMP_NS = 1_700_000_000_250_000_000
FRAME_ID = "front_optical"
HEIGHT, WIDTH = 3, 4
XY = [[0.0, 0.0], [1.5, 2.25], [3.0, 1.0]]
BEARINGS = [[0.0, 0.0, 1.0], [0.5, -0.5, 0.707106769], [-0.25, 0.0, 0.96824586]]
SCORES = [20.0, 35.5, 101.0]
SETTINGS = {"n": 9, "ring": "circle", "threshold": 20}
TIMING = {"queue_s": 0.0, "decode_s": 0.000125, "detect_s": 0.0025, "total_s": 0.003}
SEQUENCE = 42
REQUEST_ID = 7
# Version 1.1 of the keypoints message: the features (scale, orientation, descriptor).
SCALES = [1.0, 1.5, 2.25]
ANGLES = [0.0, 0.5, -1.25]
DESCRIPTORS = np.arange(3 * 32, dtype=np.uint8).reshape(3, 32)
DESCRIPTOR = "orb"
IMAGE = np.arange(HEIGHT * WIDTH, dtype=np.uint8).reshape(HEIGHT, WIDTH) * 20
GID = bytes(range(0xA0, 0xB0))


def _values() -> dict[str, Any]:
    return {
        "stamp_ns": STAMP_NS,
        "frame_id": FRAME_ID,
        "height": HEIGHT,
        "width": WIDTH,
        "sequence": SEQUENCE,
        "truncated": False,
        "positions": XY,
        "bearings": BEARINGS,
        "scores": SCORES,
        "settings": SETTINGS,
        "timing": {k: float(np.float32(v)) for k, v in TIMING.items()},
        "scales": SCALES,
        "angles": ANGLES,
        "descriptors": DESCRIPTORS.tolist(),
        "descriptor": DESCRIPTOR,
    }


def vectors() -> dict[str, tuple[bytes, dict[str, Any]]]:
    """``{file name: (bytes, description)}`` of every vector."""
    kps = SimpleNamespace(
        xy=np.array(XY, np.float32),
        bearings=np.array(BEARINGS, np.float32),
        scores=np.array(SCORES, np.float32),
        truncated=False,
        image_size_hw=(HEIGHT, WIDTH),
        scales=np.array(SCALES, np.float32),
        angles=np.array(ANGLES, np.float32),
        descriptors=DESCRIPTORS,
        descriptor=DESCRIPTOR,
    )
    msg = keypoints_message(
        kps,
        frame_id=FRAME_ID,
        sequence=SEQUENCE,
        stamp_ns=STAMP_NS,
        settings=SETTINGS,
        timing=TIMING,
    )
    values = _values()
    annotation = {
        "timestamp_ns": STAMP_NS,
        "type": 1,
        "thickness": 4.0,
        "points": (np.array(XY) + 0.5).tolist(),
        "outline_color": [0.1, 1.0, 0.2, 1.0],
    }
    raw = RawImage(
        frame_id=FRAME_ID,
        width=WIDTH,
        height=HEIGHT,
        encoding="mono8",
        step=WIDTH,
        data=IMAGE.tobytes(),
    )
    raw.timestamp.FromNanoseconds(STAMP_NS)
    image = {
        "stamp_ns": STAMP_NS,
        "frame_id": FRAME_ID,
        "height": HEIGHT,
        "width": WIDTH,
        "encoding": "mono8",
        "is_bigendian": False,
        "step": WIDTH,
        "data": IMAGE.ravel().tolist(),
    }
    ros_topic = "/front/image_raw"

    def ros(type_name: str, topic: str) -> dict[str, Any]:
        return {
            "type": type_name,
            "encoding": "cdr",
            "type_hash": type_hash(type_name),
            "key_expr": topic_key(0, topic, type_name, type_hash(type_name)),
        }

    return {
        "keypoints.cdr": (
            encode_keypoints_cdr(msg),
            {
                **ros(KEYPOINTS_TYPE, f"{ros_topic}/keypoints"),
                "zenoh_encoding": KEYPOINTS_CDR_ENCODING,
                "values": values,
            },
        ),
        "keypoints.pb": (
            encode_keypoints_proto(msg),
            {
                "type": KEYPOINTS_PROTO,
                "encoding": "protobuf",
                "zenoh_encoding": KEYPOINTS_ENCODING,
                "key_expr": key("front", "keypoints"),
                "values": values,
            },
        ),
        "annotations.cdr": (
            encode_annotations_cdr(kps.xy, STAMP_NS),
            {**ros(ANNOTATIONS_TYPE, f"{ros_topic}/annotations"), "values": annotation},
        ),
        "annotations.pb": (
            annotations_proto(kps.xy, STAMP_NS).SerializeToString(),
            {"type": ANNOTATIONS_PROTO, "encoding": "protobuf", "values": annotation},
        ),
        "image_mono8.cdr": (
            encode_image_cdr(
                RosImage(STAMP_NS, FRAME_ID, HEIGHT, WIDTH, "mono8", False, WIDTH, IMAGE.tobytes())
            ),
            {**ros(IMAGE_TYPE, ros_topic), "zenoh_encoding": ROS_RAW_ENCODING, "values": image},
        ),
        "attachment.bin": (
            Attachment(SEQUENCE, STAMP_NS, GID).encode(),
            {
                "type": "rmw_zenoh attachment",
                "encoding": "binary",
                "values": {"sequence": SEQUENCE, "timestamp_ns": STAMP_NS, "gid": GID.hex()},
            },
        ),
        "frame_mono8.pb": (
            raw.SerializeToString(),
            {
                "type": "foxglove.RawImage",
                "encoding": "protobuf",
                "zenoh_encoding": RAW_ENCODING,
                "key_expr": key("front", "image"),
                "values": image,
            },
        ),
        "attachment_v1.bin": (
            WireAttachment(SEQUENCE, STAMP_NS, REQUEST_ID).encode(),
            {
                "type": "spherefast v1 attachment",
                "encoding": "binary: u64 sequence, i64 stamp_ns, u64 request_id, little-endian",
                "values": {"sequence": SEQUENCE, "stamp_ns": STAMP_NS, "request_id": REQUEST_ID},
            },
        ),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=OUT, help="folder (default: tests/golden/wire)")
    p.add_argument("--check", action="store_true", help="only check the committed vectors")
    args = p.parse_args(argv)
    files = {name: data for name, (data, _) in vectors().items()}
    index = {
        name: {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data), **desc}
        for name, (data, desc) in vectors().items()
    }
    files["vectors.json"] = (json.dumps(index, indent=2) + "\n").encode()
    if args.check:
        stale = [
            n
            for n, d in files.items()
            if not (args.out / n).exists() or (args.out / n).read_bytes() != d
        ]
        for name in stale:
            print(f"{args.out / name} differs from what the codecs write now", file=sys.stderr)
        return 1 if stale else 0
    args.out.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (args.out / name).write_bytes(data)
    print(f"wrote {len(files)} files to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
