"""A rotation-invariant 256-bit binary descriptor sampled on the sphere, through the lens.

ORB (Rublee et al., ICCV 2011) compares 256 pairs of smoothed intensities in a 31 x 31
pixel patch turned to the intensity centroid's direction (Rosin 1999). On a fisheye or
catadioptric image a patch near the rim is squeezed radially and turned, so the same
scene point gives a different pixel patch in the centre and at the rim. Here the patch
lives on the unit sphere instead (in the spirit of SPHORB, Zhao et al., IJCV 2015, for
calibrated lenses rather than panoramas):

* **Patch.** The tangent plane at the keypoint's bearing ``b``, with the frame ``(e1, e2)``
  of the minimal rotation taking the optical axis to ``b`` (the frame of the sphere rings),
  and a radius of ``R = patch_rings * rc / f0 * scale`` radians: ``patch_rings`` (5) ring
  radii of the detector (``rc`` px at the optical axis, ``f0`` px per radian there; at the
  centre of the image that is ORB's 15 px) times the keypoint's scale (1 without one).
* **Through the lens.** The 3 x 3 points ``b + R (i e1 + j e2)``, ``i, j in {-1, 0, 1}``, are
  projected on the device (:mod:`spherefast_warp.kernels.projection`); the quadratic part
  of the biquadratic through them maps tangent-plane points to pixels for every sample
  (within 0.09 px of the exact projection at incidences up to 95 degrees on the 190-degree
  lens, tested).
* **Smoothing.** Every sample is the sum of a ``(2h + 1)^2`` pixel box (the integral image,
  computed once per frame), ``h = round(box_frac * r_px)`` with ``r_px`` the patch radius in
  pixels at that keypoint (``sqrt |det J|`` of the patch map): the box shrinks with the
  lens's local resolution, as ORB's 7 x 7 Gaussian is to its 15 px radius (``box_frac``
  0.2). Sample positions are rounded to the nearest pixel, as ORB's are.
* **Orientation.** ``theta = atan2(m01, m10)`` of the box sums at the 113 grid points of
  the unit disc (6 steps to the radius) on the tangent plane: the intensity centroid
  measured on the sphere patch.
* **Bits.** 256 point pairs of :data:`PATTERN` (uniform in the patch, integers in units of
  R / 127, drawn once by :func:`generate_pattern`), rotated by theta; bit ``k`` of byte
  ``b`` is 1 when the box sum at the first point of pair ``8 b + k`` is below the
  second's (OpenCV's bit order: ORB descriptors and ours go through the same
  ``cv2.BFMatcher(cv2.NORM_HAMMING)``).
* **Rim rule.** A keypoint is dropped (``keep`` False) when any of the 9 control points
  leaves the model's valid field of view (incidence beyond ``max_incidence``), lands less
  than ``h + 1`` px from the image border, or, with a mask, on a masked pixel; or when
  its bearing points straight backwards (no tangent frame). The 4 corner control points lie
  at ``R sqrt 2``, beyond the sampled disc: the rule is conservative.

Exactness: intensities, moments and comparisons are integers; every float is float64 from
``+ - * / sqrt`` in a fixed order without FMA contraction, and the incidence angle comes from
a series of those (:func:`~spherefast_warp.kernels.projection.atan2_basic`), so
``tests/descriptor_reference.py`` (NumPy) reproduces every bit on the CPU; on CUDA the same
IEEE operations give the same bits (``tests/test_descriptor.py`` checks the device there).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from .camera import CameraModel
from .device import ensure_loaded, resolve_device
from .errors import ImageShapeError, ParameterError
from .images import to_gray_u8
from .kernels.descriptor import (
    DESCRIPTOR_BYTES,
    ORIENT_GRID,
    ORIENT_ROWS,
    bits_kernel,
    integral_col_add,
    integral_col_blocks,
    integral_col_carry,
    integral_rows,
    integral_serial,
    orient_kernel,
    patch_kernel,
)
from .kernels.projection import projection_model

#: Patch radius in ring radii of the detector (ORB's 15 px over FAST's 3 px circle).
PATCH_RINGS = 5.0
#: Box half-width over the patch radius in pixels (ORB: a sigma-2 Gaussian at 15 px).
BOX_FRAC = 0.2
#: Descriptor length, bits.
DESCRIPTOR_BITS = 8 * DESCRIPTOR_BYTES
#: Rows per block of the integral image's column scan on CUDA.
INTEGRAL_BLOCK_ROWS = 32
#: Fewest keypoints per CPU thread.
MIN_BAND = 64
#: Name of the descriptor type (the ``descriptor`` field of the wire and of MCAP).
DESCRIPTOR_NAME = "sphere-brief-256"


def generate_pattern(seed: int = 20261222, pairs: int = 256, min_len: float = 0.15) -> np.ndarray:
    """Draw the comparison pattern: BRIEF's uniform pairs (Calonder et al. 2010, G I).

    Both points of a pair are uniform in the unit disc (the patch), rounded to 1/127 of
    the radius; pairs shorter than ``min_len`` radii are redrawn (their comparisons are
    dominated by noise). Uniform pairs matched better than BRIEF's Gaussian ones (G II,
    sigma 0.3-0.5 radii) in the matching evaluation: 0.86 / 0.84 / 0.85 against 0.81 /
    0.81 / 0.84 (sigma 0.5) in the central, middle and rim bands (ideal 190-degree lens).
    :data:`PATTERN` is this function's output, written out so that it cannot change with
    NumPy's random streams (a test compares the two).

    Returns:
        ``[pairs, 4]`` int32 ``(u1, v1, u2, v2)`` in units of R / 127 (u along e1, v along e2).
    """
    rng = np.random.default_rng(seed)
    out: list[list[int]] = []
    while len(out) < pairs:
        p = rng.uniform(-1.0, 1.0, size=4)
        if p[0] ** 2 + p[1] ** 2 > 1 or p[2] ** 2 + p[3] ** 2 > 1:
            continue
        q = np.round(p * 127).astype(int)
        if np.hypot(q[0] - q[2], q[1] - q[3]) < min_len * 127:
            continue
        if q[0] ** 2 + q[1] ** 2 > 127**2 or q[2] ** 2 + q[3] ** 2 > 127**2:
            continue
        out.append(q.tolist())
    return np.array(out, dtype=np.int32)


# fmt: off
#: ``generate_pattern()``: 256 pairs ``(u1, v1, u2, v2)``, units of R / 127.
PATTERN = np.array([
      -9, -75, -33,  97,   29,  68,  89,  -4,  -79, -57, -92,  43,  123, -28, -51,  72,
      88, -24,  -6,  45,   35,  -3,  90,  71,  -88,  54,  -6,-111,   53, -62,-118, -32,
     -48,  95, -82,  41,  100, -52,  68, -42,  -43, -82,  71,   0,    1, -75, -23,  47,
      80,  68,  19,  28,   27, 110, -32,  12,  -21,  79, -77,   7,  -28, -89,  46, 110,
      60,  20, -65,  -3,   40, -98, 112, -38,   46, -30,  78,  -3,   70,   9,  19, -62,
      58,   7, -27, -99,  -45, -49,  -8, -85,   83,  90,   3, -34,  100, -27, -32, -66,
      78, 100,  76, -48,  -63, -79, -68,  67,   10,  -4,-116,   5,  105, -55,-102,  35,
    -104, -38, -43, 104,   38,  77,  42, -41,    3,-114,  71, -17,  -81,  -1,  84,  37,
    -123,   4, -34,  52,  111, -40, -15,  15,  -49, -95, -35,  10,  -81,  50, -48, -29,
      92,  24, -13,  13,   -2, -83,   9, -18,   48,  77,   3, -13,   40,  53, -15,   2,
      39,  67,  97,  36, -113,  37,  76, -22,  -74,  74,  44, -19,   75, -72,  24, -36,
     -77,-100, -61, -15,   61,-108, -16, -49, -117,   0, -91,  44,   89,  -3,  39, -39,
     -21, -36,  44,  78,  -20, 119,  16, -42,   96,  18, -22,  -8,  -87,  13, -52,  33,
     -48,  46, -82,  94,  109,  41, -18,-119,   44,  42,-115,  25,   82,  72,-102,  70,
      67,  -5, -68,  28,  -45, -46,-117,  46,  -29,-104,  15,-111,  -15, -40, -15,  42,
     -26,  52,  61, -86,    0, -55,   7,  90,   73, -41,  28, -36,   63,  14, -25, -45,
      68,   2,-123,  16,  -92,  54,  52, -14,   36,  29, -38, -28,   56, -37,  79,  70,
      57, -15,  87,   0,  -71, -41, -71,  10,  108, -16,  32,  64,   13, -97,-111,  26,
     -23, -86,  38,  -5,    9,  67, -91, -34,   94, -31, -37, 114,   92,  60,-107, -50,
    -115, -31,  -8,  92,   48,  19, -16,  -4, -110, -55, -10,  16,   16, -94,  68, -44,
     -79,  73,  88,  83,   -8,  49,   7,-101,  -49,  62,  48, -79,   47, -21, -76,  84,
     -60, -80,  89,  57,  -21, 122,  15, -48,   70, -44, -32,-119,  -17, -57, -67,  90,
      55, -92, -31,  41,  -65,  57, -90, -11,   67, -48,  -1,-125,  102,  54, -73, -49,
     -21, 116, -61,  75,   -7,-126, 106,  -9,  -74,  39, -68, -46,  -90, -63,  66,  28,
      41,  45, -58,  97,  -20,  24,  21,   8,    7,  41, -13,  74,  108,  11,  35,-106,
      63,  10, -48,   8,  -86, -44,  68,  22,   67,   2,  78,  68,  -47,  95,  75,  69,
     110,  51, -99,  59,   45,  77, -57,  20,   11,  91, -23,  59,  117, -41,-113,  41,
      31,  35,-105,  70,  -16,  63,  79,  72,  -99,  69,  18,  71,   41, -67, 104,  43,
      11,  83,  40,  15,  -50,  82,  31,  43,  -82, -46, -89,  65,   49, -35,  13,  81,
      88,   8, -31, 104,   74,  -6,   2,  47,  -94,  68,  58,  87,   61, 100,  10,  83,
     -13, -76,  58,  44,  -43,  54, -80, -12,   37,  62, -74, -89,   65,   0,-110, -20,
      47, 117,  64, -62,   81, -38,  36,  -4,   -1, -71,  26, -89,  -95, -10, -24, -23,
    -110,  12,  27,  13,  -37,  79,  75, -55, -117, -33,  72, -60, -111, -27, 110, -49,
      49,  16, 108,  42,   63,  24,-109,  46,   92,  24, 100,  75,   21,-109,  85, -67,
     -16,  87,   8, 126,   99,   5,  29,  93,  -84,  57,-116, -25,  -49,  11, -98, -20,
      59, -63, 117,  31,  -54, -95,-120, -19,  -29, -13,  49, -71,  -93,  -9,  34,-101,
     -66, -50,  51,  39,   18, 102,  48, -73,    9,   5, -17, -74,   78,  28, -46, -63,
      17, 124, -61, 106,  -35,   8,  87,  34,   35, -62, -45,  41, -123,   5, -29, -77,
     -69,  30,  59, -29,   95,  36, 117, -22,   25,  62, 117,  18,  -99,  10, -40,  56,
     -19,  45,  69, 105, -122,  18, -32,  44,  108, -27,  97, -69,  -20, -84, -28, -47,
      68,  83, -15, -72,  -18, -36, -59, -58,    3, 103,  69,   6,   89, -52, -92,  -3,
     -40,  26,  86,   8,  -57, -44, -15, -99,    4,  78,  51, -32,  -51,   2, -11, -62,
       3,  93,  74,  35,   70,   6, -57,  15,   93,  29, -56, -94,  119,  21, -51, -54,
     -63,   1,-101,  17,  -92,  81,-108, -65,   25,  43, -38, -78,   64,  56, -29,  35,
     -16,  34,   3,  13, -101, -56,   3,  22,  -39, -55,  17, -79,    5,   9,  37,  75,
     -15, -15,  95,  45,  -66, -37,  52,  15,    1,-115, -37, -98,  -44, -40, -16,-102,
      40,  57,   4, -50,   37, -62, 105,  34,   31, -92, -25,-111,  -62,  17,  75,  65,
     -40, -74,  82,  54,  -20,-114, 116, -30,  -20, -98, 107,  36,   12,  92,   2, -70,
      -2, -44,  25, -48,    3,  -5,  50, -60,  -60,-106,  81,  47,   18,-115, -82,   6,
       1, -37,  21, 112,  -48,-101,  92, -47, -112,  16,   4, -58,    9,  29, -12, 113,
     -21,  55,  20,  21,  -92, -50, -52,  56,   66, -60, -69, -52,   16,  24,  -4,-100,
     112, -17,  61, -50,    8,   2,  75,  18,   -5,  53,  45,  93, -101, -45, -59, -38,
     -39, -96, -53,  84,  -32, -37, 114, -46,  116, -44,  99, -12,  -12,  55,  62,  96,
     -57,  86,   4, -10,   24,  25,  49, -49,   -5,  57,  -1, -12,  -28,-118, -39,  57,
      -6,  50, -32, -86,    0,   2, -52, -38,  -34, -16, -64,   5,  -78,  93, -42,  50,
      91,  70, -46, -53,  -91,   6, -80,  90,   92, -12, -99, -65,   45,  95,  60,  58,
      63,-100,  73,  23,  -21,  47,  74,  24,  104,  31, -82, -91,   58,  -8,  45,  92,
      86, -16,  63, -81,   67, -12,-107, -45,  -61, 106,  -7,  52, -110, -60,  57,  92,
     102,  34,  45,  63,   50, 112,  43,  71,  -83, -13, -41,  40, -117, -40,  19, -78,
     -90, -73,  34, -53,   98,   3,  89,  83,   54, -92, -20,  -9,   30,  89,  20,  31,
      -9,  74, -40,  68,  -30, 110, -79,  91,   93,  75, -34, -99,   82, -59,  68,  40,
       2, -64,  89, -35,    0,-123,  34, -80,   16, 104,  38, 106,  -70,  92,  93,  26,
      -4,  59,  20, -98,  -42,  47,  23, 110,  100,  67,  67, -26,   50,  85,-109, -26,
      36, -86, -14,  46,   40,  62, -43,  81,  124,  12,  55, -53,   63, -13,  87,  37,
], dtype=np.int32).reshape(256, 4)
# fmt: on
PATTERN.setflags(write=False)


@dataclass(frozen=True, eq=False)
class Described:
    """What :meth:`SphereDescriptor.compute` returns for ``N`` keypoints.

    Attributes:
        keep: ``[N]`` bool, False for keypoints dropped by the rim rule (module docstring).
        descriptors: ``[N, 32]`` uint8 (zeros where not kept).
        angles: ``[N]`` float32 radians, the orientation on the tangent plane (from e1
            towards e2).
        image_angles: ``[N]`` float32 degrees in [0, 360), the same direction in the image
            (x right, y down: OpenCV's ``KeyPoint.angle``); -1 where not kept.
        box: ``[N]`` int32 box half-width, pixels.
    """

    keep: np.ndarray
    descriptors: np.ndarray
    angles: np.ndarray
    image_angles: np.ndarray
    box: np.ndarray


class SphereDescriptor:
    """Computes sphere descriptors for one camera on one device.

    Args:
        model: the camera; its class needs a device projection
            (:func:`~spherefast_warp.kernels.projection.projection_model`).
        rc: the detector's ring radius at the optical axis, pixels (``detector.lut.rc``).
        device: Warp device; None picks CUDA when present.
        patch_rings: patch radius in ring radii, > 0.
        box_frac: box half-width over the patch's pixel radius, in [0, 1].
        threads: CPU threads sharing the keypoints (None: all cores; 1 on CUDA).

    Raises:
        ParameterError: an unknown camera class, a bad ``rc``, ``patch_rings`` or ``box_frac``.
        DeviceError: the device does not exist.

    Example:
        >>> import numpy as np
        >>> from spherefast_warp import EquidistantModel
        >>> cam = EquidistantModel.from_fov(190.0, size_hw=(240, 240))
        >>> img = np.random.default_rng(0).integers(0, 256, (240, 240)).astype(np.uint8)
        >>> d = SphereDescriptor(cam, rc=3.0, device="cpu")
        >>> out = d.compute(img, np.array([[0.0, 0.0, 1.0]], np.float32))
        >>> out.keep.tolist(), out.descriptors.shape
        ([True], (1, 32))
    """

    def __init__(
        self,
        model: CameraModel,
        *,
        rc: float,
        device: str | None = None,
        patch_rings: float = PATCH_RINGS,
        box_frac: float = BOX_FRAC,
        threads: int | None = None,
    ) -> None:
        if not isinstance(model, CameraModel):
            raise ParameterError(f"model must be a CameraModel, got {type(model).__name__}")
        dm = projection_model(model)
        if dm is None:
            raise ParameterError(
                f"{type(model).__name__} has no device projection: the sphere descriptor "
                "supports the library's own camera classes"
            )
        for name, value, lo, hi in (
            ("rc", rc, 0.0, 1e4),
            ("patch_rings", patch_rings, 0.0, 1e3),
            ("box_frac", box_frac, 0.0, 1.0),
        ):
            v = float(value)
            ok = np.isfinite(v) and (lo < v if name != "box_frac" else lo <= v) and v <= hi
            if not ok:
                raise ParameterError(f"{name} must be in ({lo:g}, {hi:g}], got {value!r}")
        self.model = model
        self.device = resolve_device(device)
        self.kind = dm.kind
        self.rc = float(rc)
        self.patch_rings = float(patch_rings)
        self.box_frac = float(box_frac)
        #: Patch radius at scale 1, radians.
        self.radius_rad = self.patch_rings * self.rc / float(model.focal_px)
        self._params = dm.to_warp(self.device)
        self._pattern: wp.array = wp.array(PATTERN, dtype=wp.vec4i, device=self.device)
        self._patch = patch_kernel(dm.kind)
        self._nomask = wp.zeros((1, 1), dtype=wp.uint8, device=self.device)
        cores = os.cpu_count() or 1
        self._threads = 1 if self.device != "cpu" else max(1, int(threads or cores))
        self._pool = ThreadPoolExecutor(self._threads) if self._threads > 1 else None
        for k in (
            integral_serial,
            integral_rows,
            integral_col_blocks,
            integral_col_carry,
            integral_col_add,
            self._patch,
            orient_kernel,
            bits_kernel,
        ):
            ensure_loaded(k, self.device)

    def __repr__(self) -> str:
        return (
            f"SphereDescriptor({type(self.model).__name__}, rc={self.rc:g}, "
            f"patch_rings={self.patch_rings:g}, box_frac={self.box_frac:g}, {self.device})"
        )

    def radii(self, scales: Any, n: int) -> np.ndarray:
        """Patch radius (radians) of ``n`` keypoints: :attr:`radius_rad` x each scale."""
        if scales is None:
            return np.full(n, self.radius_rad, dtype=np.float64)
        s = np.asarray(scales, dtype=np.float64).reshape(-1)
        if s.shape != (n,) or not np.all(np.isfinite(s) & (s > 0)):
            raise ParameterError(f"scales must be [N] = [{n}] positive numbers, got {s.shape}")
        return self.radius_rad * s

    def compute(self, image: Any, bearings: Any, scales: Any = None, mask: Any = None) -> Described:
        """Describe keypoints given by their bearings.

        Args:
            image: ``[H, W]`` uint8 gray (or what
                :func:`~spherefast_warp.images.to_gray_u8` converts), the camera's size.
            bearings: ``[N, 3]`` unit bearings, OpenCV camera frame (float32 as
                :attr:`Keypoints.bearings`).
            scales: ``[N]`` keypoint scales (patch radius multiplier), or None (1).
            mask: optional ``[H, W]``, non-zero where the patch may lie (rim rule).

        Returns:
            :class:`Described`.

        Raises:
            ImageShapeError: a bad image.
            ParameterError: bad bearings, scales or mask.
        """
        gray = to_gray_u8(image, self.model.size_hw)
        b = np.ascontiguousarray(bearings, dtype=np.float32)
        if b.ndim != 2 or b.shape[1] != 3:
            raise ParameterError(f"bearings must be [N, 3], got shape {b.shape}")
        if not np.all(np.isfinite(b)):
            raise ParameterError("bearings must be finite")
        n = b.shape[0]
        radius = self.radii(scales, n)
        dev = self.device
        h, w = gray.shape
        mask_wp: wp.array | None = None
        if mask is not None:
            m = np.asarray(mask)
            if m.shape != (h, w):
                raise ImageShapeError(f"mask is {m.shape[::-1]} (w, h) but the image is {w}x{h}")
            mask_wp = wp.array(np.ascontiguousarray(m != 0, dtype=np.uint8), device=dev)
        if n == 0:
            empty = np.zeros(0, np.float32)
            return Described(
                np.zeros(0, bool), np.zeros((0, DESCRIPTOR_BYTES), np.uint8), empty, empty,
                np.zeros(0, np.int32),
            )  # fmt: skip
        out = self.launch(
            wp.array(gray, dtype=wp.uint8, device=dev),
            wp.array(b, dtype=wp.vec3, device=dev),
            wp.array(radius, dtype=wp.float64, device=dev),
            mask_wp,
        )
        desc, angle, image_angle, box, keep = out
        return Described(
            keep=keep.numpy().astype(bool),
            descriptors=desc.numpy(),
            angles=angle.numpy(),
            image_angles=image_angle.numpy(),
            box=box.numpy(),
        )

    def launch(
        self, img: wp.array, bearings: wp.array, radius: wp.array, mask: wp.array | None = None
    ) -> tuple[wp.array, wp.array, wp.array, wp.array, wp.array]:
        """The kernels on device arrays (no checks, no copies; the benchmark times this).

        Args:
            img: uint8 ``[H, W]``; bearings: vec3 ``[N]`` (N > 0); radius: float64 ``[N]``
                radians; mask: uint8 ``[H, W]`` or None; all on :attr:`device`.

        Returns:
            ``(descriptors uint8 [N, 32], angles float32 [N], image_angles float32 [N],
            box int32 [N], keep int32 [N])`` device arrays.
        """
        dev = self.device
        h, w = img.shape
        n = bearings.shape[0]
        integral = wp.zeros((h + 1, w + 1), dtype=wp.uint32, device=dev)
        if dev == "cpu":
            wp.launch(integral_serial, dim=1, inputs=[img, integral], device=dev)
        else:
            rpb = INTEGRAL_BLOCK_ROWS
            blocks = (h + rpb - 1) // rpb
            carry = wp.empty((blocks, w + 1), dtype=wp.uint32, device=dev)
            wp.launch(integral_rows, dim=h, inputs=[img, integral], device=dev)
            wp.launch(integral_col_blocks, dim=(blocks, w), inputs=[integral, rpb], device=dev)
            wp.launch(integral_col_carry, dim=w, inputs=[integral, rpb, carry], device=dev)
            wp.launch(integral_col_add, dim=(h, w), inputs=[integral, rpb, carry], device=dev)
        coef = wp.empty((n, 18), dtype=wp.float64, device=dev)
        box = wp.empty(n, dtype=wp.int32, device=dev)
        keep = wp.empty(n, dtype=wp.int32, device=dev)
        m10 = wp.empty((n, ORIENT_ROWS), dtype=wp.int64, device=dev)
        m01 = wp.empty((n, ORIENT_ROWS), dtype=wp.int64, device=dev)
        desc = wp.empty((n, DESCRIPTOR_BYTES), dtype=wp.uint8, device=dev)
        angle = wp.empty(n, dtype=wp.float32, device=dev)
        image_angle = wp.empty(n, dtype=wp.float32, device=dev)
        use_mask = int(mask is not None)
        mask = self._nomask if mask is None else mask
        # CUDA: one thread per disc row / per byte. The CPU runs a launch's threads one after
        # the other: there one thread per keypoint saves the per-thread set-up, and bands of
        # keypoints go to several CPU threads (each launch on views of the arrays)
        rows, nbytes = (ORIENT_ROWS, DESCRIPTOR_BYTES) if dev == "cpu" else (1, 1)

        def band(k0: int, k1: int) -> None:
            sl = slice(k0, k1)
            m = k1 - k0
            wp.launch(
                self._patch,
                dim=m,
                inputs=[
                    self._params, bearings[sl], radius[sl], w, h, mask, use_mask,
                    wp.float64(self.box_frac),
                ],
                outputs=[coef[sl], box[sl], keep[sl]],
                device=dev,
            )  # fmt: skip
            wp.launch(
                orient_kernel,
                dim=(m, ORIENT_ROWS // rows + (ORIENT_ROWS % rows > 0)),
                inputs=[coef[sl], box[sl], keep[sl], integral, ORIENT_GRID, rows],
                outputs=[m10[sl], m01[sl]],
                device=dev,
            )
            wp.launch(
                bits_kernel,
                dim=(m, DESCRIPTOR_BYTES // nbytes),
                inputs=[coef[sl], box[sl], keep[sl], integral, m10[sl], m01[sl], self._pattern,
                        nbytes],
                outputs=[desc[sl], angle[sl], image_angle[sl]],
                device=dev,
            )  # fmt: skip

        if self._pool is None or n < 2 * MIN_BAND:
            band(0, n)
        else:
            edges = np.linspace(0, n, self._threads + 1).round().astype(int)
            jobs = [self._pool.submit(band, int(a), int(b)) for a, b in zip(edges, edges[1:])]
            for j in jobs:
                j.result()
        return desc, angle, image_angle, box, keep
