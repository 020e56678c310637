"""Uncompressed image buffers -> detector-ready arrays: the one raw-image decoder.

Every raw image the service and the MCAP tools meet goes through :func:`decode_raw_image`:
a Foxglove ``RawImage`` on the wire or in a recording (protobuf, JSON, CDR) and a ROS 2
``sensor_msgs/msg/Image``. It returns what the detector takes, ``uint8`` ``[H, W]`` (mono)
or ``[H, W, 3]`` BGR, and raises :class:`~spherefast_service.codec.errors.ImageDecodeError` (a
:class:`~spherefast_service.codec.errors.CodecError`: the wire's error code and a skip ``reason``).

Encodings (:data:`RAW_ENCODINGS`; names as in ROS 2 ``sensor_msgs/image_encodings.hpp``
and Foxglove's ``RawImage``, matched case-insensitively):

* ``mono8``, ``8UC1``: as they are;
* ``mono16``, ``16UC1``: ``v >> 8`` (the full 16-bit range onto 0..255, as ``cv_bridge``
  scales 16-bit to 8-bit);
* ``bgr8``, ``8UC3`` as they are; ``rgb8`` swapped; ``bgra8``, ``8UC4``, ``rgba8`` lose
  their alpha; ``rgb16``, ``bgr16``, ``rgba16``, ``bgra16`` likewise after ``>> 8``;
* ``bayer_rggb8``, ``bayer_bggr8``, ``bayer_gbrg8``, ``bayer_grbg8`` (and their ``16``
  variants, ``>> 8`` first): demosaiced to BGR by OpenCV (bilinear), the pattern named by
  the colours of the top-left 2x2 block, read row by row;
* ``uyvy`` (= ROS ``yuv422``) and ``yuyv`` (= ROS ``yuv422_yuy2``): YUV 4:2:2 to BGR by
  OpenCV (ITU-R BT.601, video range: Y in 16..235); the width must be even;
* ``32FC1``: intensities in 0..1, scaled by 255 and clipped to 0..255 (OpenCV's own
  convention for float images, as ``cv2.imshow`` shows them); NaN and infinities become 0.
  A depth image in metres is not an intensity image: convert it before sending.

16- and 32-bit samples honour ``is_bigendian`` (Foxglove's are always little-endian).
Rows may be padded (``step`` > width x bytes per pixel); sizes are checked before
anything is allocated.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ImageDecodeError

# Pixel cap for a decoded frame (a 8192 x 8192 image), checked before decoding.
DEFAULT_MAX_PIXELS = 1 << 26


@dataclass(frozen=True)
class RawEncoding:
    """How one encoding lays out its pixels and becomes mono or BGR.

    Attributes:
        samples: samples per pixel in the buffer (2 for YUV 4:2:2: Y and U or V).
        dtype: NumPy dtype of one sample, little-endian (``"u1"``, ``"u2"``, ``"f4"``).
        to_bgr: ``cv2.cvtColor`` code applied after scaling to 8 bits, or None (kept).
    """

    samples: int
    dtype: str
    to_bgr: int | None = None


def _table() -> dict[str, RawEncoding]:
    table = {
        "mono8": RawEncoding(1, "u1"),
        "8uc1": RawEncoding(1, "u1"),
        "mono16": RawEncoding(1, "u2"),
        "16uc1": RawEncoding(1, "u2"),
        "bgr8": RawEncoding(3, "u1"),
        "8uc3": RawEncoding(3, "u1"),
        "rgb8": RawEncoding(3, "u1", cv2.COLOR_RGB2BGR),
        "bgra8": RawEncoding(4, "u1", cv2.COLOR_BGRA2BGR),
        "8uc4": RawEncoding(4, "u1", cv2.COLOR_BGRA2BGR),
        "rgba8": RawEncoding(4, "u1", cv2.COLOR_RGBA2BGR),
        "bgr16": RawEncoding(3, "u2"),
        "rgb16": RawEncoding(3, "u2", cv2.COLOR_RGB2BGR),
        "bgra16": RawEncoding(4, "u2", cv2.COLOR_BGRA2BGR),
        "rgba16": RawEncoding(4, "u2", cv2.COLOR_RGBA2BGR),
        "uyvy": RawEncoding(2, "u1", cv2.COLOR_YUV2BGR_UYVY),
        "yuv422": RawEncoding(2, "u1", cv2.COLOR_YUV2BGR_UYVY),
        "yuyv": RawEncoding(2, "u1", cv2.COLOR_YUV2BGR_YUYV),
        "yuv422_yuy2": RawEncoding(2, "u1", cv2.COLOR_YUV2BGR_YUYV),
        "32fc1": RawEncoding(1, "f4"),
    }
    # OpenCV 4.5+ names its Bayer codes after the top-left 2x2 block, as ROS does.
    bayer = {
        "rggb": cv2.COLOR_BayerRGGB2BGR,
        "bggr": cv2.COLOR_BayerBGGR2BGR,
        "gbrg": cv2.COLOR_BayerGBRG2BGR,
        "grbg": cv2.COLOR_BayerGRBG2BGR,
    }
    for pattern, code in bayer.items():
        table[f"bayer_{pattern}8"] = RawEncoding(1, "u1", code)
        table[f"bayer_{pattern}16"] = RawEncoding(1, "u2", code)
    return table


_ENCODINGS = _table()
#: Every encoding :func:`decode_raw_image` reads (lower case; matching ignores case).
RAW_ENCODINGS = tuple(_ENCODINGS)


def raw_encoding(encoding: str) -> RawEncoding:
    """The layout of ``encoding`` (case-insensitive).

    Raises:
        ImageDecodeError: ``unknown-encoding`` (code ``unsupported_encoding``).
    """
    found = _ENCODINGS.get(encoding.strip().lower())
    if found is None:
        raise ImageDecodeError(
            "unknown-encoding",
            f"raw encoding {encoding!r} is not one of {', '.join(RAW_ENCODINGS)}",
        )
    return found


def decode_raw_image(
    data: bytes | bytearray | memoryview,
    *,
    width: int,
    height: int,
    encoding: str,
    step: int = 0,
    is_bigendian: bool = False,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> np.ndarray:
    """Decode an uncompressed image buffer (see the module docstring for the encodings).

    Args:
        data: pixel bytes, ``step`` bytes per row (rows may be padded; the last row's
            padding may be missing).
        width: image width, pixels.
        height: image height, pixels.
        encoding: ROS 2 / Foxglove encoding name.
        step: bytes per row; 0 means tightly packed.
        is_bigendian: byte order of 16- and 32-bit samples.
        max_pixels: largest ``width * height`` accepted, checked before decoding.

    Returns:
        ``uint8`` ``[H, W]`` or ``[H, W, 3]`` BGR, C-contiguous. It may share memory with
        ``data`` (read-only) when ``data`` is ``bytes`` (or a memoryview of ``bytes``) and
        needs no conversion.

    Raises:
        ImageDecodeError: ``unknown-encoding`` (an encoding not in
            :data:`RAW_ENCODINGS`), ``bad-size`` (empty, odd YUV width, a step shorter
            than a row, too little data) or ``too-large`` (more than ``max_pixels``).

    Example:
        >>> decode_raw_image(bytes([1, 2, 3, 4]), width=2, height=2, encoding="mono8").tolist()
        [[1, 2], [3, 4]]
    """
    layout = raw_encoding(encoding)
    width, height, step = int(width), int(height), int(step)
    if width <= 0 or height <= 0:
        raise ImageDecodeError("bad-size", f"image size {width}x{height} is empty")
    if width * height > max_pixels:
        raise ImageDecodeError(
            "too-large", f"image is {width}x{height}, more than {max_pixels} pixels"
        )
    if layout.samples == 2 and width % 2:
        raise ImageDecodeError("bad-size", f"{encoding} needs an even width, got {width}")
    itemsize = int(layout.dtype[1:])
    row = width * layout.samples * itemsize
    step = step or row
    if step < row:
        raise ImageDecodeError(
            "bad-size", f"step {step} is less than a {encoding} row of {width} px ({row} bytes)"
        )
    need = step * (height - 1) + row
    if len(data) < need:
        raise ImageDecodeError(
            "bad-size",
            f"data is {len(data)} bytes but {encoding} {width}x{height} with step {step} "
            f"needs {need}",
        )
    buf = np.frombuffer(data, dtype=np.uint8, count=need)
    if step == row:
        rows = buf.reshape(height, row)
    else:
        rows = np.lib.stride_tricks.as_strided(buf, shape=(height, row), strides=(step, 1))
    order = ">" if is_bigendian and itemsize > 1 else "<"
    samples = np.ascontiguousarray(rows).view(order + layout.dtype)
    shape = (height, width) if layout.samples == 1 else (height, width, layout.samples)
    pixels = _to_u8(samples.reshape(shape))
    if layout.to_bgr is not None:
        return cv2.cvtColor(pixels, layout.to_bgr)
    owner = data.obj if isinstance(data, memoryview) else data
    if not isinstance(owner, bytes) and np.may_share_memory(pixels, buf):
        return pixels.copy()  # a view of a buffer its owner may reuse
    return pixels


def _to_u8(samples: np.ndarray) -> np.ndarray:
    if samples.dtype.kind == "f":
        scaled = np.nan_to_num(samples.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        return np.rint(np.clip(scaled * 255.0, 0.0, 255.0)).astype(np.uint8)
    if samples.dtype.itemsize == 2:
        return (samples >> 8).astype(np.uint8)
    return samples
