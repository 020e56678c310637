"""The detectors the evaluation compares, behind one interface.

A :class:`DetectorSpec` names a configuration (OpenCV's FAST, or one of ours) and the
detection mask it uses (none, the calibration's valid region, or the automatic one);
calling :meth:`DetectorSpec.build` for a camera gives a function
``(image, mask=None) -> Detections`` with the ring table it uses as ``lut`` (OpenCV's:
``reach_px``, its ring's radius), for the suite to keep each mask the ring's reach from
the border.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from ..camera.base import CameraModel
from ..config import DetectorConfig, RingSpec
from ..detector import SphereFast
from ..ring import PLANAR_OFFSETS, RingLUT, build_lut

#: The detection masks a spec can use (see :mod:`spherefast_warp.valid_region`).
MASKS = ("none", "calibration", "auto")

# Ring tables are shared by every configuration of a comparison that uses the same
# camera, ring table (DetectorConfig.ring_spec) and mask: building them dominates the
# suite's run time otherwise. The entry keeps the model and mask alive, so their ids
# cannot be reused by others.
_LUTS: dict[tuple, tuple[CameraModel, np.ndarray | None, RingLUT]] = {}


def shared_lut(model: CameraModel, spec: RingSpec, mask: np.ndarray | None) -> RingLUT:
    key = (id(model), spec, None if mask is None else id(mask))
    if key not in _LUTS:
        lut = build_lut(model, ring=spec.ring, rc=spec.rc, k=spec.k, mask=mask, layout=spec.layout)
        _LUTS[key] = (model, mask, lut)
    return _LUTS[key][2]


@dataclass(frozen=True)
class Detections:
    """Detections as plain arrays, sorted best first."""

    xy: np.ndarray  # [N, 2] pixels
    bearings: np.ndarray  # [N, 3]
    scores: np.ndarray  # [N]

    def top(self, k: int) -> Detections:
        return Detections(self.xy[:k], self.bearings[:k], self.scores[:k])

    def __len__(self) -> int:
        return int(self.xy.shape[0])


@dataclass(frozen=True)
class DetectorSpec:
    """One detector configuration of the comparison.

    Attributes:
        name: label in tables and plots.
        ring: a ring mode; "default" for the detector's own defaults (ring, rc, apex
            shift, merge and edge test exactly as ``SphereFast(model)`` picks them); or
            None for OpenCV's ``FastFeatureDetector`` (n = 9 only; for other n the baseline is our
            "planar" ring, which equals OpenCV at n = 9).
        apex_shift: apex shift fraction (0: off).
        merge: merge radius in multiples of the ring radius (0: 3x3 NMS only).
        edge: edge-response rejection ratio (0: off; see
            :mod:`spherefast_warp.kernels.edge`).
        rc9: ring radius at the axis for n = 9, pixels.
        rc12: ring radius for n >= 12 (a wider ring suits the longer arc).
        mask: one of :data:`MASKS`: no detection mask, the calibration's valid region,
            or the automatic one (calibration and frames), each kept the ring's reach
            from the border.
        overrides: ``(option, value)`` pairs replacing the default configuration's
            (with ``ring="default"``: the default with one part switched off).
    """

    name: str
    ring: str | None
    apex_shift: float = 0.0
    merge: float = 0.0
    edge: float = 0.0
    rc9: float = 3.0
    rc12: float = 3.0
    mask: str = "none"
    overrides: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if self.mask not in MASKS:
            raise ValueError(f"mask must be one of {MASKS}, got {self.mask!r}")

    def rc(self, n: int) -> float:
        return self.rc9 if n < 12 else self.rc12

    def build(
        self, model: CameraModel, *, n: int, threshold: int, mask: np.ndarray | None = None
    ) -> Callable[..., Detections]:
        """``(image, mask=None) -> Detections``; ``mask`` (per call) applies on top of the
        build-time ``mask``."""
        if self.ring is None and n == 9:
            fd = cv2.FastFeatureDetector.create(
                threshold, True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16
            )

            def opencv(image: np.ndarray, frame_mask: np.ndarray | None = None) -> Detections:
                both = (
                    mask
                    if frame_mask is None
                    else (frame_mask if mask is None else mask & frame_mask)
                )
                kps = fd.detect(image, mask=None if both is None else both.astype(np.uint8))
                xy = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
                sc = np.array([k.response for k in kps], np.float64)
                order = np.lexsort((xy[:, 0], xy[:, 1], -sc)) if len(sc) else np.zeros(0, int)
                xy, sc = xy[order], sc[order]
                b, _ = model.unproject(xy)
                return Detections(xy, b, sc)

            opencv.radius_px = np.asarray(3.0)  # type: ignore[attr-defined]
            opencv.reach_px = float(np.hypot(*np.asarray(PLANAR_OFFSETS, float).T).max())  # type: ignore[attr-defined]
            return opencv
        if self.ring == "default":  # the detector's own ring, rc, apex shift and merge
            config = DetectorConfig(threshold=threshold, n=n, max_keypoints=1_000_000)
            config = config.replace(**dict(self.overrides))
        else:
            ring = self.ring or "planar"
            config = DetectorConfig(
                ring=ring,
                rc=self.rc(n) if ring != "planar" else None,
                threshold=threshold,
                n=n,
                apex_shift=self.apex_shift,
                merge=self.merge,
                edge=self.edge,
                max_keypoints=1_000_000,
            )
        lut = shared_lut(model, config.ring_spec(), mask)
        det = SphereFast(model, config, mask=mask, lut=lut)

        def ours(image: np.ndarray, frame_mask: np.ndarray | None = None) -> Detections:
            k = det.detect(image, mask=frame_mask)
            return Detections(k.xy.astype(np.float64), k.bearings.astype(np.float64), k.scores)

        ours.radius_px = det.lut.radius_px  # type: ignore[attr-defined]
        ours.lut = det.lut  # type: ignore[attr-defined]
        return ours


#: The report's seed modes, the interpolation control and our candidates.
SEED_DETECTORS = (
    DetectorSpec("opencv", None),
    DetectorSpec("circle", "circle"),
    DetectorSpec("constant", "constant"),
    DetectorSpec("linear", "linear"),
    DetectorSpec("lens", "lens"),
)
