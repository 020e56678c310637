"""spherefast: FAST corners on the sphere for fisheye and omnidirectional cameras."""

import importlib.metadata as _metadata

from .camera import CameraModel, EquidistantModel, OCamModel
from .config import DetectorConfig
from .detector import DEFAULT_RING, SphereFast
from .errors import (
    CalibrationError,
    CalibrationWarning,
    DeviceError,
    ImageShapeError,
    ParameterError,
    SphereFastError,
)
from .feature2d import SphereFastFeature2D
from .keypoints import Keypoints
from .region_tracker import ValidRegionTracker
from .ring import RingLUT, build_lut
from .valid_region import ValidRegion, valid_region

__all__ = [
    "DEFAULT_RING",
    "DetectorConfig",
    "Keypoints",
    "RingLUT",
    "SphereFast",
    "SphereFastFeature2D",
    "ValidRegion",
    "ValidRegionTracker",
    "valid_region",
    "build_lut",
    "CalibrationError",
    "CalibrationWarning",
    "CameraModel",
    "DeviceError",
    "EquidistantModel",
    "ImageShapeError",
    "OCamModel",
    "ParameterError",
    "SphereFastError",
]
try:  # one source of truth: the installed distribution's metadata (pyproject.toml)
    __version__ = _metadata.version("spherefast")
except _metadata.PackageNotFoundError:  # a source tree used without installing it
    __version__ = "0+unknown"
