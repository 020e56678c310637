"""Small MCAP inputs of every supported kind, shared by the ``test_mcap_*`` modules.

Frames are 48 x 64 synthetic images (seeded blocks plus noise) through a small
OCamCalib lens; each writer here is an independent path to a file, so that the
reader is tested against what other tools write.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.writer import Writer
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.writer import Writer as Ros2Writer

from spherefast_service.ros_images import (
    ROS_COMPRESSED_IMAGE_MSGDEF,
    ROS_IMAGE_MSGDEF,
    array_to_ros_compressed,
    array_to_ros_image,
)
from spherefast_warp import OCamModel

SIZE_HW = (48, 64)
T0 = 1_700_000_000_000_000_000
PERIOD = 50_000_000
KINDS = ("ros2-raw", "ros2-png", "fg-raw-pb", "fg-png-pb", "fg-raw-json", "fg-png-json")


def small_model() -> OCamModel:
    """A 48 x 64 OCamCalib lens (about 150 degrees across the image's width)."""
    return OCamModel([-30.0, 0.0, 0.012], (23.5, 31.5), (1.0, 0.0, 0.0), SIZE_HW)


def frames(n: int = 4, seed: int = 0) -> list[np.ndarray]:
    """``n`` uint8 frames with bright rectangles (corners) on a dark ground, seeded."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        img = np.full(SIZE_HW, 40, np.uint8)
        for _ in range(5):
            y, x = rng.integers(4, SIZE_HW[0] - 14), rng.integers(4, SIZE_HW[1] - 14)
            img[y : y + rng.integers(6, 12), x : x + rng.integers(6, 12)] = rng.integers(150, 250)
        img = np.clip(img + rng.normal(0, 2, SIZE_HW), 0, 255).astype(np.uint8)
        out.append(img)
    return out


def write_calib(path: Path) -> Path:
    path.write_text(small_model().to_text())
    return path


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def write_ros2(
    path: Path,
    imgs: list[np.ndarray],
    *,
    compressed: bool = False,
    topic: str = "/cam/image_raw",
    chunk_size: int = 1 << 20,
) -> Path:
    """ROS 2 ``sensor_msgs/msg/Image`` (mono8) or ``CompressedImage`` (PNG), via mcap-ros2."""
    with open(path, "wb") as fh:
        w = Ros2Writer(fh, chunk_size=chunk_size)
        if compressed:
            schema = w.register_msgdef(
                "sensor_msgs/msg/CompressedImage", ROS_COMPRESSED_IMAGE_MSGDEF
            )
        else:
            schema = w.register_msgdef("sensor_msgs/msg/Image", ROS_IMAGE_MSGDEF)
        for i, img in enumerate(imgs):
            t = T0 + i * PERIOD
            msg = (
                array_to_ros_compressed(img, stamp_ns=t + 7, frame_id="cam", fmt="png")
                if compressed
                else array_to_ros_image(img, stamp_ns=t + 7, frame_id="cam")
            )
            w.write_message(topic, schema, msg, log_time=t, publish_time=t, sequence=i)
        w.finish()
    return path


def write_foxglove_pb(
    path: Path, imgs: list[np.ndarray], *, compressed: bool = False, topic: str = "/cam/image"
) -> Path:
    """Foxglove ``RawImage`` (mono8) or ``CompressedImage`` (PNG), protobuf."""
    with open(path, "wb") as fh, ProtobufWriter(fh) as w:
        for i, img in enumerate(imgs):
            t = T0 + i * PERIOD
            if compressed:
                msg = CompressedImage(frame_id="cam", format="png", data=_png(img))
            else:
                msg = RawImage(
                    frame_id="cam",
                    width=img.shape[1],
                    height=img.shape[0],
                    encoding="mono8",
                    step=img.shape[1],
                    data=img.tobytes(),
                )
            msg.timestamp.FromNanoseconds(t + 7)
            w.write_message(topic, msg, log_time=t, publish_time=t, sequence=i)
    return path


def write_foxglove_json(
    path: Path,
    imgs: list[np.ndarray],
    *,
    compressed: bool = False,
    topic: str = "/cam/image",
    extra: list[bytes] | None = None,
) -> Path:
    """Foxglove images in JSON encoding (bytes base64), as Foxglove's own tools write them."""
    name = "foxglove.CompressedImage" if compressed else "foxglove.RawImage"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name, "jsonschema", json.dumps({"type": "object"}).encode())
        cid = w.register_channel(topic, "json", sid)
        for i, img in enumerate(imgs):
            t = T0 + i * PERIOD
            obj: dict = {
                "timestamp": {"sec": (t + 7) // 10**9, "nsec": (t + 7) % 10**9},
                "frame_id": "cam",
            }
            if compressed:
                obj.update(format="png", data=base64.b64encode(_png(img)).decode())
            else:
                obj.update(
                    width=img.shape[1],
                    height=img.shape[0],
                    encoding="mono8",
                    step=img.shape[1],
                    data=base64.b64encode(img.tobytes()).decode(),
                )
            w.add_message(cid, t, json.dumps(obj).encode(), t, i)
        for j, data in enumerate(extra or []):
            w.add_message(cid, T0 + (len(imgs) + j) * PERIOD, data, 0, 0)
        w.finish()
    return path


def write_kind(kind: str, path: Path, imgs: list[np.ndarray]) -> Path:
    """One of :data:`KINDS`."""
    comp = "png" in kind
    if kind.startswith("ros2"):
        return write_ros2(path, imgs, compressed=comp)
    if kind.endswith("pb"):
        return write_foxglove_pb(path, imgs, compressed=comp)
    return write_foxglove_json(path, imgs, compressed=comp)


def test_small_model_round_trips_through_its_text(tmp_path: Path) -> None:
    path = write_calib(tmp_path / "c.txt")
    again = OCamModel.from_file(path)
    np.testing.assert_allclose(again.pol, small_model().pol)
    assert again.size_hw == SIZE_HW


def test_frames_are_seeded_and_textured() -> None:
    a, b = frames(2, seed=3), frames(2, seed=3)
    np.testing.assert_array_equal(a[1], b[1])
    assert a[0].std() > 20
