"""Image messages <-> NumPy: ROS 2 ``sensor_msgs`` and Foxglove (protobuf or JSON).

Every decoder returns what the detector takes: ``uint8`` ``[H, W]`` (mono) or
``[H, W, 3]`` BGR:

* raw pixels through :func:`spherefast_service.codec.decode_raw_image`, the decoder the service
  uses too (every encoding a camera driver emits: mono, colour, Bayer, YUV 4:2:2, 16-bit,
  32FC1; see :mod:`spherefast_service.codec.raw_image`);
* compressed JPEG / PNG / WebP through ``cv2.imdecode`` (16-bit PNG scaled by ``>> 8``).

Anything else (``compressedDepth``, video codecs) raises
:class:`~spherefast_service.codec.ImageDecodeError` with a short ``reason`` so that
callers can count skips by kind.

References:
    ``sensor_msgs/msg/Image`` and ``CompressedImage`` (ROS 2 common_interfaces);
    Foxglove's ``RawImage``/``CompressedImage`` schemas (bytes are base64 in JSON).
"""

from __future__ import annotations

import base64
from typing import Any

import cv2
import numpy as np

from .codec import ImageDecodeError, decode_compressed_image, decode_raw_image

#: ROS 2 message definitions as rosbag2 writes them into MCAP schemas (ros2msg).
_HEADER_DEFS = (
    "================================================================================\n"
    "MSG: std_msgs/Header\n"
    "builtin_interfaces/Time stamp\n"
    "string frame_id\n"
    "================================================================================\n"
    "MSG: builtin_interfaces/Time\n"
    "int32 sec\n"
    "uint32 nanosec\n"
)
ROS_IMAGE_MSGDEF = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
    "uint8 is_bigendian\nuint32 step\nuint8[] data\n" + _HEADER_DEFS
)
ROS_COMPRESSED_IMAGE_MSGDEF = "std_msgs/Header header\nstring format\nuint8[] data\n" + _HEADER_DEFS

# Decoded message objects -> arrays -----------------------------------------------------


def ros_stamp_ns(header: Any) -> int:
    """``std_msgs/Header`` stamp as integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def ros_image_to_array(msg: Any) -> np.ndarray:
    """A decoded ``sensor_msgs/msg/Image`` (e.g. from mcap-ros2-support) as an array.

    Raises:
        ImageDecodeError: see :func:`spherefast_service.codec.decode_raw_image`.
    """
    return decode_raw_image(
        msg.data,
        width=msg.width,
        height=msg.height,
        encoding=msg.encoding,
        step=msg.step,
        is_bigendian=bool(msg.is_bigendian),
    )


def ros_compressed_to_array(msg: Any) -> np.ndarray:
    """A decoded ``sensor_msgs/msg/CompressedImage`` as an array.

    Raises:
        ImageDecodeError: see :func:`~spherefast_service.codec.decode_compressed_image`.
    """
    return decode_compressed_image(msg.data, msg.format)[0]


def foxglove_json_to_array(
    obj: dict[str, Any], schema_name: str
) -> tuple[np.ndarray, int, str, tuple[str, bytes] | None]:
    """A Foxglove ``RawImage`` or ``CompressedImage`` in JSON encoding (bytes as base64).

    Args:
        obj: the parsed JSON object.
        schema_name: ``"foxglove.RawImage"`` or ``"foxglove.CompressedImage"``.

    Returns:
        ``(image, stamp_ns, frame_id, compressed)``; ``compressed`` is ``(format, bytes)``
        for a ``CompressedImage``, else None.

    Raises:
        ImageDecodeError: ``bad-message`` for missing/ill-typed fields, or the errors of
            :func:`~spherefast_service.codec.decode_raw_image` /
            :func:`~spherefast_service.codec.decode_compressed_image`.
    """
    try:
        data = base64.b64decode(obj.get("data", ""), validate=True)
        ts = obj.get("timestamp") or {}
        stamp_ns = int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0))
        frame_id = str(obj.get("frame_id", ""))
        compressed = None
        if schema_name.endswith("RawImage"):
            image = decode_raw_image(
                data,
                width=int(obj["width"]),
                height=int(obj["height"]),
                encoding=str(obj["encoding"]),
                step=int(obj.get("step", 0)),
            )
        else:
            compressed = (str(obj.get("format", "")), data)
            image = decode_compressed_image(data, compressed[0])[0]
    except ImageDecodeError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ImageDecodeError("bad-message", f"malformed {schema_name} JSON: {exc}") from exc
    return image, stamp_ns, frame_id, compressed


# Arrays -> ROS 2 message dicts (for mcap_ros2.writer.Writer.write_message) -------------


def _ros_header(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id}


def array_to_ros_image(image: np.ndarray, *, stamp_ns: int, frame_id: str) -> dict[str, Any]:
    """A ``sensor_msgs/msg/Image`` dict: ``mono8`` for 2-D, ``bgr8`` for 3-channel uint8."""
    img = np.ascontiguousarray(image)
    if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise ValueError(f"expected uint8 HxW or HxWx3, got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    return {
        "header": _ros_header(stamp_ns, frame_id),
        "height": h,
        "width": w,
        "encoding": "mono8" if img.ndim == 2 else "bgr8",
        "is_bigendian": 0,
        "step": img.strides[0],
        "data": img.tobytes(),
    }


def array_to_ros_compressed(
    image: np.ndarray, *, stamp_ns: int, frame_id: str, fmt: str = "jpeg", quality: int = 90
) -> dict[str, Any]:
    """A ``sensor_msgs/msg/CompressedImage`` dict holding a JPEG or PNG of ``image``."""
    ext = ".jpg" if fmt == "jpeg" else f".{fmt}"
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.shape} image as {fmt}")
    return {"header": _ros_header(stamp_ns, frame_id), "format": fmt, "data": buf.tobytes()}
