"""OpenCV's ``Feature2D`` interface over :class:`~spherefast_warp.detector.SphereFast`.

The detector gives ``cv2.KeyPoint``; any OpenCV descriptor extractor (ORB by default,
SIFT, ...) or ``descriptor="sphere"``, the rotation-invariant binary descriptor sampled on
the sphere through the lens (:mod:`spherefast_warp.descriptor`), describes them, so
spherefast drops into an OpenCV matching pipeline in place of
``cv2.FastFeatureDetector`` (Rosten & Drummond 2006; rings after the 2010 ETH ASL report
on FAST in omnidirectional images).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from .descriptor import DESCRIPTOR_BYTES, DESCRIPTOR_NAME
from .detector import SphereFast
from .errors import ParameterError
from .images import to_gray_u8
from .keypoints import FAST_KEYPOINT_SIZE, Keypoints
from .ring import PLANAR_OFFSETS

#: Mean radius of OpenCV's radius-3 circle (3.04 px): a ring of this mean radius has
#: OpenCV FAST's keypoint size, 7.
_PLANAR_RADIUS_PX = float(np.linalg.norm(PLANAR_OFFSETS, axis=1).mean())


class SphereFastFeature2D:
    """A ``cv2.Feature2D``-style detector and descriptor: spherefast corners, OpenCV
    descriptors.

    ``detect``, ``compute`` and ``detectAndCompute`` take and return what OpenCV's own
    ``Feature2D`` does (a list of ``cv2.KeyPoint``; descriptors as an ``[M, D]`` array, or
    None when no keypoint is left, as OpenCV returns). :meth:`describe` returns the same
    descriptors with spherefast's :class:`~spherefast_warp.keypoints.Keypoints` (bearings
    included) of the keypoints the descriptor kept.

    Each ``cv2.KeyPoint`` (:meth:`Keypoints.to_cv2`) carries ``response`` = the FAST
    score, ``angle`` = -1 (none measured: ORB then describes it upright), ``octave`` = 0,
    ``class_id`` = its index in the detection, and ``size`` = the diameter of the
    detector's ring at that pixel: OpenCV FAST's 7 px scaled by the ring's mean image
    radius there over the radius-3 circle's (3.04 px), so the ``"planar"`` ring gives
    OpenCV's 7 everywhere, a sphere ring the size its lens-shaped ring has at that pixel.
    (The ``"radial"`` layout stores no per-pixel ring: there every keypoint gets the size
    at the optical axis.) The first call measures the ring at every pixel once per table
    (:attr:`RingLUT.radius_px`: about a second for 2 megapixels on one CPU core).

    Args:
        detector: the :class:`~spherefast_warp.detector.SphereFast` that finds the corners.
        descriptor: any OpenCV descriptor extractor, i.e. an object with
            ``compute(image, keypoints) -> (keypoints, descriptors)``; None:
            ``cv2.ORB.create()``; ``"sphere"``: the sphere descriptor (256 bits, Hamming,
            like ORB's), which gives each kept keypoint its ``angle`` and drops those whose
            patch leaves the field of view (:mod:`spherefast_warp.descriptor`'s rim rule).
            It is given the detector's uint8 gray image. ORB drops keypoints closer than
            its ``edgeThreshold`` (31 px) to the border: ``compute`` returns only the kept
            ones, in the same order as their descriptor rows.

    Raises:
        ParameterError: ``detector`` is not a SphereFast, or ``descriptor`` has no
            ``compute``.

    Example:
        Match two frames of one textured scene, the second moved 3 px right and 2 px down:

        >>> import cv2, numpy as np
        >>> from spherefast_warp import EquidistantModel, SphereFast, SphereFastFeature2D
        >>> rng = np.random.default_rng(0)
        >>> scene = cv2.GaussianBlur(rng.uniform(0, 255, (260, 340)), (0, 0), 2.0)
        >>> scene = cv2.normalize(scene, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        >>> a, b = scene[10:250, 10:330], scene[8:248, 7:327]
        >>> cam = EquidistantModel.from_fov(190.0, size_hw=(240, 320))
        >>> f2d = SphereFastFeature2D(SphereFast(cam, device="cpu"))  # ORB descriptors
        >>> kp_a, des_a = f2d.detectAndCompute(a)
        >>> kp_b, des_b = f2d.detectAndCompute(b)
        >>> matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        >>> matches = matcher.match(des_a, des_b)
        >>> moved = np.array([np.subtract(kp_b[m.trainIdx].pt, kp_a[m.queryIdx].pt)
        ...                   for m in matches])
        >>> len(matches) > 100, bool(np.mean(np.hypot(*(moved - (3, 2)).T) < 1.5) > 0.9)
        (True, True)
    """

    def __init__(self, detector: SphereFast, descriptor: Any = None) -> None:
        if not isinstance(detector, SphereFast):
            raise ParameterError(f"detector must be a SphereFast, got {type(detector).__name__}")
        if descriptor is None:
            descriptor = cv2.ORB.create()
        elif isinstance(descriptor, str):
            if descriptor != "sphere":
                raise ParameterError(
                    'descriptor must be "sphere", None (ORB) or an OpenCV descriptor extractor '
                    f"with compute(image, keypoints); got str {descriptor!r}"
                )
            descriptor = _SphereExtractor(detector)
        if not callable(getattr(descriptor, "compute", None)):
            raise ParameterError(
                f"descriptor must be an OpenCV descriptor extractor with compute(image, "
                f"keypoints), e.g. cv2.ORB.create(); got {type(descriptor).__name__}"
            )
        self.detector = detector
        self.descriptor = descriptor

    def __repr__(self) -> str:
        return f"SphereFastFeature2D({self.detector!r}, {self.getDefaultName()})"

    # -- cv2.Feature2D (OpenCV's camelCase names) ------------------------------------------

    def detect(self, image: Any, mask: Any = None) -> list[cv2.KeyPoint]:
        """Corners of ``image`` as ``cv2.KeyPoint``, best score first.

        Args:
            image: as :meth:`SphereFast.detect` takes it (uint8 gray or BGR, floats by
                :func:`~spherefast_warp.images.to_gray_u8`'s rule), the calibration's size.
            mask: optional ``[H, W]``, non-zero where detection is allowed (this call only).

        Raises:
            ImageShapeError: an image of the wrong size, channels or values.
            ParameterError: a bad mask.
        """
        return self._to_cv2(self.detector.detect(image, mask))

    def compute(self, image: Any, keypoints: Any) -> tuple[list[cv2.KeyPoint], np.ndarray | None]:
        """Descriptors of ``keypoints`` (any ``cv2.KeyPoint``, ours or not) in ``image``.

        Returns:
            (the keypoints the descriptor kept, their ``[M, D]`` descriptors in the same
            order; None when none was kept, as OpenCV returns).

        Raises:
            ImageShapeError: an image of the wrong size, channels or values.
        """
        gray = to_gray_u8(image, self.detector.model.size_hw)
        kept, descriptors = self.descriptor.compute(gray, list(keypoints))
        return list(kept), descriptors

    def detectAndCompute(
        self, image: Any, mask: Any = None
    ) -> tuple[list[cv2.KeyPoint], np.ndarray | None]:
        """:meth:`detect`, then :meth:`compute` on the same image (converted once)."""
        gray = to_gray_u8(image, self.detector.model.size_hw)
        return self.compute(gray, self.detect(gray, mask))

    def defaultNorm(self) -> int:
        """The descriptor's norm for ``cv2.BFMatcher`` (``cv2.NORM_HAMMING`` for ORB)."""
        return int(self.descriptor.defaultNorm())

    def descriptorSize(self) -> int:
        return int(self.descriptor.descriptorSize())

    def descriptorType(self) -> int:
        return int(self.descriptor.descriptorType())

    def getDefaultName(self) -> str:
        """OpenCV's style of name: ``"Feature2D.SphereFast+ORB"``."""
        get = getattr(self.descriptor, "getDefaultName", None)
        name = str(get()) if callable(get) else type(self.descriptor).__name__
        return f"Feature2D.SphereFast+{name.removeprefix('Feature2D.')}"

    # -- spherefast's own results ----------------------------------------------------------

    def describe(self, image: Any, mask: Any = None) -> tuple[Keypoints, np.ndarray]:
        """Detect and describe, returning spherefast's keypoints (with their bearings).

        Returns:
            (:class:`~spherefast_warp.keypoints.Keypoints` of the keypoints the descriptor
            kept, best score first; their ``[M, D]`` descriptors, row ``i`` describing
            keypoint ``i``, ``[0, D]`` when there is none).

        Raises:
            ImageShapeError: an image of the wrong size, channels or values.
            ParameterError: a bad mask, or a descriptor that rewrote the keypoints'
                ``class_id`` (which maps them back to the detection).
        """
        gray = to_gray_u8(image, self.detector.model.size_hw)
        kps = self.detector.detect(gray, mask)
        kept, descriptors = self.compute(gray, self._to_cv2(kps))
        index = np.array([k.class_id for k in kept], dtype=np.intp)
        if len(np.unique(index)) != len(index) or np.any((index < 0) | (index >= len(kps))):
            raise ParameterError(
                f"descriptor {self.getDefaultName()} changed the keypoints' class_id, which "
                "describe() needs to map them back: use compute() instead"
            )
        if descriptors is None:  # OpenCV's "no keypoint left"
            dtype = np.uint8 if self.descriptorType() == cv2.CV_8U else np.float32
            descriptors = np.zeros((0, self.descriptorSize()), dtype)
        order = np.argsort(index, kind="stable")  # best score first, as detected
        return kps.select(index[order]), np.asarray(descriptors)[order]

    def _to_cv2(self, kps: Keypoints) -> list[cv2.KeyPoint]:
        return kps.to_cv2(self._sizes(kps))

    def _sizes(self, kps: Keypoints) -> np.ndarray:
        """Each keypoint's ring diameter, pixels (class docstring)."""
        x, y = kps.pixels[:, 0], kps.pixels[:, 1]
        r = self.detector.lut.radius_px[y, x].astype(np.float64)  # computed once per table
        r[r <= 0] = float(self.detector.lut.rc)  # "radial": no stored ring
        return FAST_KEYPOINT_SIZE * r / _PLANAR_RADIUS_PX


class _SphereExtractor:
    """The sphere descriptor behind OpenCV's ``compute(image, keypoints)`` interface.

    Keypoints are lifted to bearings with the host's ``model.unproject`` (any
    ``cv2.KeyPoint``, ours or not) at scale 1; the kept ones come back as copies with their
    image ``angle``, ``class_id`` unchanged.
    """

    def __init__(self, detector: SphereFast) -> None:
        from .features import descriptor_for  # features imports this module's neighbours

        self._describer = descriptor_for(detector)

    def compute(
        self, image: np.ndarray, keypoints: list[cv2.KeyPoint]
    ) -> tuple[list[cv2.KeyPoint], np.ndarray | None]:
        if not keypoints:
            return [], None
        xy = np.array([k.pt for k in keypoints], dtype=np.float64)
        bearings, ok = self._describer.model.unproject(xy)
        bearings[~ok] = (0.0, 0.0, -1.0)  # outside the field of view: dropped by the rim rule
        out = self._describer.compute(image, bearings.astype(np.float32))
        kept = np.flatnonzero(out.keep)
        if kept.size == 0:
            return [], None
        moved = []
        for i in kept.tolist():
            k = keypoints[i]
            angle = float(out.image_angles[i])
            moved.append(cv2.KeyPoint(k.pt[0], k.pt[1], k.size, angle, k.response, k.octave,
                                      k.class_id))  # fmt: skip
        return moved, out.descriptors[kept]

    def defaultNorm(self) -> int:
        return int(cv2.NORM_HAMMING)

    def descriptorSize(self) -> int:
        return DESCRIPTOR_BYTES

    def descriptorType(self) -> int:
        return int(cv2.CV_8U)

    def getDefaultName(self) -> str:
        return DESCRIPTOR_NAME
