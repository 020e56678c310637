"""Generate the sample MCAP recordings in ``recordings/`` (synthetic fisheye sequences).

Two recordings, each with its OCamCalib ``calib_results.txt``:

* ``fisheye_ros2.mcap`` (profile ``ros2``, CDR, written by mcap-ros2-support): a camera
  rig moving through a checkerboard room; ``/front/image_raw`` is
  ``sensor_msgs/msg/Image`` (``mono8``) and ``/rear/image_raw/compressed`` is
  ``sensor_msgs/msg/CompressedImage`` (JPEG) of a second, backward-looking camera with
  the same lens. Calibration: ``fisheye_ros2_calib.txt``.
* ``fisheye_foxglove.mcap`` (protobuf): ``/camera/image/compressed`` is
  ``foxglove.CompressedImage`` (JPEG) in a room of boxes, through a lens with an
  off-centre principal point and a slight affine stretch.
  Calibration: ``fisheye_foxglove_calib.txt``.

Each lens also gets ``fisheye_<name>_mask.png``, its image circle minus 4 px: the mask
that keeps the detector off the circle's black border.

The lenses are OCamCalib polynomials fitted (float64, degree 6) to an equidistant
fisheye, and every frame is ray-traced through the OCamCalib model itself, so the
calibration files are exact for the images. Pixels outside the image circle are black,
as on a real circular fisheye. Everything is seeded: running the script again writes
identical images (file bytes differ only if the libraries' writers change).

Usage::

    .venv/bin/python tools/make_recordings.py [--out recordings] [--frames 30] [--jobs 2]
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.writer import Writer as Ros2Writer

from spherefast_service.ros_images import (
    ROS_COMPRESSED_IMAGE_MSGDEF,
    ROS_IMAGE_MSGDEF,
    array_to_ros_compressed,
    array_to_ros_image,
)
from spherefast_warp import EquidistantModel, OCamModel
from spherefast_warp.evaluation.render import render, rotation_about
from spherefast_warp.evaluation.scenes import Scene, blocks_world, checkerboard_room

SIZE_HW = (480, 640)
START_NS = 1_700_000_000 * 1_000_000_000  # a fixed epoch: reproducible files
PERIOD_NS = 100_000_000  # 10 Hz
JPEG_QUALITY = 85


@dataclass(frozen=True)
class Lens:
    """An OCamCalib lens and the radius of its image circle (pixels)."""

    model: OCamModel
    circle_px: float


def fisheye_lens(
    fov_deg: float, center_rc: tuple[float, float], affine: tuple[float, float, float]
) -> Lens:
    """An OCamCalib polynomial fitted to an equidistant lens of ``fov_deg`` on the image.

    The image circle is inscribed in the image's height; the direct polynomial is
    ``pol(rho) = -rho / tan(rho / f)`` (the toolbox's scene-at-minus-z convention),
    least-squares fitted over the circle plus 5 %.
    """
    eq = EquidistantModel.from_fov(fov_deg, size_hw=SIZE_HW)
    circle = SIZE_HW[0] / 2.0 - 8.0
    rho = np.linspace(1e-6, circle * 1.05, 600)
    z = -rho / np.tan(rho / eq.f)
    pol = np.polynomial.polynomial.polyfit(rho, z, 6)
    return Lens(OCamModel(pol, center_rc, affine, SIZE_HW), circle)


def lenses() -> dict[str, Lens]:
    return {
        "ros2": fisheye_lens(190.0, (239.5, 319.5), (1.0, 0.0, 0.0)),
        "foxglove": fisheye_lens(185.0, (243.2, 316.8), (1.0004, 0.0003, -0.0002)),
    }


def trajectory(i: int, n: int, yaw0: float) -> tuple[np.ndarray, np.ndarray]:
    """Pose ``i`` of ``n``: a slow loop of 0.3 m radius with yaw and a little pitch/roll.

    Returns ``(R, t)`` with camera coordinates ``R @ (X - t)`` (render's convention).
    """
    s = 2.0 * np.pi * i / n
    t = np.array([0.3 * np.sin(s), -0.1 + 0.05 * np.sin(2 * s), 0.3 * (1 - np.cos(s))])
    cam_to_world = (
        rotation_about((0, 1, 0), yaw0 + 0.6 * np.sin(s))
        @ rotation_about((1, 0, 0), 0.12 * np.sin(3 * s))
        @ rotation_about((0, 0, 1), 0.08 * np.cos(2 * s))
    )
    return cam_to_world.T, t


def _render_one(args: tuple[Lens, Scene, np.ndarray, np.ndarray]) -> np.ndarray:
    lens, scene, rot, t = args
    img = render(
        lens.model, scene, rotation=rot, translation=t, supersample=2, blur_sigma=0.5
    ).image
    cy, cx = lens.model.center_rc
    yy, xx = np.mgrid[0 : SIZE_HW[0], 0 : SIZE_HW[1]]
    img[np.hypot(yy - cy, xx - cx) > lens.circle_px] = 0
    return img


def render_frames(
    lens: Lens, scene: Scene, n: int, yaw0: float, pool: ProcessPoolExecutor
) -> list[np.ndarray]:
    jobs = [(lens, scene, *trajectory(i, n, yaw0)) for i in range(n)]
    return list(pool.map(_render_one, jobs))


def write_ros2(path: str, front: list[np.ndarray], rear: list[np.ndarray]) -> None:
    """The ROS 2 recording: raw front camera, JPEG rear camera, both 10 Hz."""
    with open(path, "wb") as fh:
        writer = Ros2Writer(fh)
        raw = writer.register_msgdef("sensor_msgs/msg/Image", ROS_IMAGE_MSGDEF)
        jpg = writer.register_msgdef("sensor_msgs/msg/CompressedImage", ROS_COMPRESSED_IMAGE_MSGDEF)
        for i, (f_img, r_img) in enumerate(zip(front, rear, strict=True)):
            stamp = START_NS + i * PERIOD_NS
            writer.write_message(
                "/front/image_raw",
                raw,
                array_to_ros_image(f_img, stamp_ns=stamp, frame_id="front"),
                log_time=stamp,
                publish_time=stamp,
                sequence=i,
            )
            msg = array_to_ros_compressed(
                r_img, stamp_ns=stamp + 1_000_000, frame_id="rear", quality=JPEG_QUALITY
            )
            writer.write_message(
                "/rear/image_raw/compressed",
                jpg,
                msg,
                log_time=stamp + 1_000_000,
                publish_time=stamp + 1_000_000,
                sequence=i,
            )
        writer.finish()


def write_foxglove(path: str, frames: list[np.ndarray]) -> None:
    """The Foxglove recording: ``foxglove.CompressedImage`` JPEG, 10 Hz."""
    with open(path, "wb") as fh, ProtobufWriter(fh) as writer:
        for i, img in enumerate(frames):
            stamp = START_NS + i * PERIOD_NS
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            assert ok
            msg = CompressedImage(frame_id="camera", format="jpeg", data=buf.tobytes())
            msg.timestamp.FromNanoseconds(stamp)
            writer.write_message(
                "/camera/image/compressed", msg, log_time=stamp, publish_time=stamp, sequence=i
            )


def circle_mask(lens: Lens, margin_px: float = 4.0) -> np.ndarray:
    """The lens's image circle minus a margin (uint8, 255 = detect): the detection mask."""
    cy, cx = lens.model.center_rc
    yy, xx = np.mgrid[0 : SIZE_HW[0], 0 : SIZE_HW[1]]
    inside = np.hypot(yy - cy, xx - cx) <= lens.circle_px - margin_px
    return np.where(inside, 255, 0).astype(np.uint8)


def write_masks(out: str) -> None:
    """``fisheye_<name>_mask.png`` for every lens (no rendering: the circle is known)."""
    for name, item in lenses().items():
        cv2.imwrite(os.path.join(out, f"fisheye_{name}_mask.png"), circle_mask(item))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="recordings", help="output folder (default recordings)")
    ap.add_argument("--frames", type=int, default=30, help="frames per camera (default 30)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="render processes")
    ap.add_argument("--masks-only", action="store_true", help="only (re)write the mask PNGs")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    write_masks(args.out)
    if args.masks_only:
        return 0
    lens = lenses()
    room = checkerboard_room((4.0, 3.0, 4.0), square_m=0.4, seed=3)
    blocks = blocks_world(n_blocks=10, seed=5)
    with ProcessPoolExecutor(max(1, args.jobs)) as pool:
        front = render_frames(lens["ros2"], room, args.frames, 0.0, pool)
        rear = render_frames(lens["ros2"], room, args.frames, np.pi, pool)
        fox = render_frames(lens["foxglove"], blocks, args.frames, 0.3, pool)
    for name, item in lens.items():
        with open(os.path.join(args.out, f"fisheye_{name}_calib.txt"), "w") as fh:
            fh.write(item.model.to_text())
    write_ros2(os.path.join(args.out, "fisheye_ros2.mcap"), front, rear)
    write_foxglove(os.path.join(args.out, "fisheye_foxglove.mcap"), fox)
    for name in sorted(os.listdir(args.out)):
        size = os.path.getsize(os.path.join(args.out, name))
        print(f"{os.path.join(args.out, name)}: {size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
