"""Features: keypoints with sphere descriptors, and Hamming matching.

:func:`detect_and_describe` runs a :class:`~spherefast_warp.detector.SphereFast` and
describes what it found with the rotation-invariant binary descriptor sampled on the sphere
(:mod:`spherefast_warp.descriptor`); :func:`describe` describes given keypoints;
:func:`match` pairs two sets by Hamming distance through OpenCV's ``cv2.BFMatcher``
(``NORM_HAMMING``), with cross-checking and Lowe's ratio test as options.
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .descriptor import DESCRIPTOR_NAME, SphereDescriptor
from .detector import SphereFast
from .errors import ParameterError
from .images import to_gray_u8
from .keypoints import Keypoints

_cache: weakref.WeakKeyDictionary[SphereFast, SphereDescriptor] = weakref.WeakKeyDictionary()
_cache_lock = threading.Lock()


@dataclass(frozen=True, eq=False)
class Features:
    """Described keypoints of one image.

    It also reads like its :class:`~spherefast_warp.keypoints.Keypoints` (``xy``,
    ``bearings``, ``scores``, ``scales``, ``truncated``, ``image_size_hw``), so that
    whatever takes keypoints (the service's messages, overlays) takes features too.

    Attributes:
        keypoints: the :class:`~spherefast_warp.keypoints.Keypoints` that were described
            (those the rim rule kept), in their detection order.
        angles: ``[N]`` float32 radians, the orientation on the tangent plane.
        image_angles: ``[N]`` float32 degrees in [0, 360), the orientation in the image
            (``cv2.KeyPoint.angle``).
        descriptors: ``[N, 32]`` uint8, 256 bits each (OpenCV's bit order).
        index: ``[N]`` int64, each keypoint's index in the keypoints given to
            :func:`describe` (for :func:`detect_and_describe`: in the detection).
        descriptor: the descriptor type name
            (:data:`~spherefast_warp.descriptor.DESCRIPTOR_NAME`).
    """

    keypoints: Keypoints
    angles: np.ndarray
    image_angles: np.ndarray
    descriptors: np.ndarray
    index: np.ndarray
    descriptor: str = DESCRIPTOR_NAME

    def __len__(self) -> int:
        return int(self.descriptors.shape[0])

    # A Keypoints look-alike (the service's message builder and the overlays read these)
    @property
    def xy(self) -> np.ndarray:
        return self.keypoints.xy

    @property
    def bearings(self) -> np.ndarray:
        return self.keypoints.bearings

    @property
    def scores(self) -> np.ndarray:
        return self.keypoints.scores

    @property
    def scales(self) -> np.ndarray | None:
        return getattr(self.keypoints, "scales", None)

    @property
    def truncated(self) -> bool:
        return self.keypoints.truncated

    @property
    def image_size_hw(self) -> tuple[int, int]:
        return self.keypoints.image_size_hw

    def to_cv2(self, size: Any = 31.0) -> list[cv2.KeyPoint]:
        """The keypoints as ``cv2.KeyPoint`` with their image angles (``class_id`` = row here).

        ``size`` is the ``cv2.KeyPoint.size`` (pixels; one number or ``[N]``): 31, ORB's
        patch, by default.
        """
        return self.keypoints.to_cv2(size, angles=self.image_angles)


def descriptor_for(detector: SphereFast) -> SphereDescriptor:
    """The :class:`SphereDescriptor` of ``detector``'s camera, ring and device (cached)."""
    if not isinstance(detector, SphereFast):
        raise ParameterError(f"detector must be a SphereFast, got {type(detector).__name__}")
    with _cache_lock:
        d = _cache.get(detector)
        if d is None:
            d = SphereDescriptor(detector.model, rc=detector.lut.rc, device=detector.device)
            _cache[detector] = d
        return d


def describe(
    detector: SphereFast, image: Any, keypoints: Keypoints, *, mask: Any = None
) -> Features:
    """Sphere descriptors of ``keypoints`` in ``image``.

    Args:
        detector: the detector whose camera, ring radius (``lut.rc``) and device are used.
        image: the frame (gray uint8 or what :func:`~spherefast_warp.images.to_gray_u8`
            converts), the camera's size.
        keypoints: :class:`~spherefast_warp.keypoints.Keypoints` (their bearings and
            scales are used).
        mask: optional ``[H, W]``, non-zero where a patch may lie (keypoints whose patch
            reaches outside are dropped, as are those leaving the field of view).

    Returns:
        :class:`Features` of the keypoints kept.

    Raises:
        ParameterError: a bad detector, keypoints or mask.
        ImageShapeError: a bad image.
    """
    if not isinstance(keypoints, Keypoints):
        raise ParameterError(f"keypoints must be Keypoints, got {type(keypoints).__name__}")
    d = descriptor_for(detector)
    scales = getattr(keypoints, "scales", None)  # None: every keypoint at scale 1
    out = d.compute(image, keypoints.bearings, scales=scales, mask=mask)
    index = np.flatnonzero(out.keep)
    return Features(
        keypoints=keypoints.select(index),
        angles=out.angles[index],
        image_angles=out.image_angles[index],
        descriptors=out.descriptors[index],
        index=index.astype(np.int64),
    )


def detect_and_describe(
    detector: SphereFast, image: Any, mask: Any = None, **overrides: Any
) -> Features:
    """Detect corners (:meth:`SphereFast.detect` with ``mask`` and per-call ``overrides``)
    and describe them.

    Example:
        Match a frame with itself turned by 90 degrees about the optical axis:

        >>> import numpy as np
        >>> from spherefast_warp import EquidistantModel, SphereFast
        >>> rng = np.random.default_rng(1)
        >>> import cv2
        >>> img = cv2.GaussianBlur(rng.uniform(0, 255, (241, 241)), (0, 0), 2.0)
        >>> img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        >>> det = SphereFast(EquidistantModel.from_fov(190.0, (241, 241)), device="cpu")
        >>> a = detect_and_describe(det, img)
        >>> b = detect_and_describe(det, np.rot90(img).copy())
        >>> pairs, dist = match(a, b, cross_check=True)
        >>> xa = a.keypoints.xy[pairs[:, 0]]
        >>> xb = b.keypoints.xy[pairs[:, 1]]
        >>> turned = np.stack([xa[:, 1], 240 - xa[:, 0]], 1)  # rot90: (x, y) -> (y, W-1-x)
        >>> bool(np.mean(np.hypot(*(xb - turned).T) < 2) > 0.8)
        True

    Raises:
        as :meth:`SphereFast.detect` and :func:`describe`.
    """
    gray = to_gray_u8(image, detector.model.size_hw)
    return describe(detector, gray, detector.detect(gray, mask, **overrides))


def match(
    a: Features | np.ndarray,
    b: Features | np.ndarray,
    *,
    cross_check: bool = False,
    ratio: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbours in Hamming distance from ``a``'s descriptors to ``b``'s.

    Args:
        a, b: :class:`Features` or ``[N, 32]`` uint8 descriptors.
        cross_check: keep only mutual nearest neighbours (``cv2.BFMatcher`` crossCheck).
        ratio: Lowe's ratio test, in (0, 1]: keep a match when its distance is below
            ``ratio`` times the second nearest's. Not combinable with ``cross_check``.

    Returns:
        ``(pairs [M, 2] int64 (row in a, row in b), distances [M] int32 bits)``, by row of a.

    Raises:
        ParameterError: descriptors that are not ``[N, D]`` uint8 of the same D, a bad
            ratio, or ``ratio`` with ``cross_check``.
    """
    da, db = _descriptors(a, "a"), _descriptors(b, "b")
    if da.shape[1] != db.shape[1]:
        raise ParameterError(f"descriptor lengths differ: {da.shape[1]} vs {db.shape[1]} bytes")
    if ratio is not None and not (0.0 < float(ratio) <= 1.0):
        raise ParameterError(f"ratio must be in (0, 1], got {ratio!r}")
    if ratio is not None and cross_check:
        raise ParameterError("ratio and cross_check cannot be combined (OpenCV's BFMatcher)")
    empty = (np.zeros((0, 2), np.int64), np.zeros(0, np.int32))
    if len(da) == 0 or len(db) == 0:
        return empty
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=bool(cross_check))
    if ratio is None:
        found = [(m.queryIdx, m.trainIdx, m.distance) for m in matcher.match(da, db)]
    else:
        found = []
        for pair in matcher.knnMatch(da, db, k=2):
            if len(pair) == 1 or (len(pair) == 2 and pair[0].distance < ratio * pair[1].distance):
                found.append((pair[0].queryIdx, pair[0].trainIdx, pair[0].distance))
    if not found:
        return empty
    arr = np.array(sorted(found), dtype=np.float64)
    return arr[:, :2].astype(np.int64), arr[:, 2].astype(np.int32)


def _descriptors(x: Any, name: str) -> np.ndarray:
    d = x.descriptors if isinstance(x, Features) else np.asarray(x)
    if d.ndim != 2 or d.dtype != np.uint8:
        raise ParameterError(f"{name} must be Features or [N, D] uint8, got {d.dtype} {d.shape}")
    return np.ascontiguousarray(d)
