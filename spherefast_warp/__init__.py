"""spherefast: FAST corners on the sphere for fisheye and omnidirectional cameras."""

import importlib.metadata as _metadata

from .camera import CameraModel, EquidistantModel, OCamModel
from .config import DetectorConfig
from .descriptor import SphereDescriptor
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
from .features import Features, detect_and_describe
from .keypoints import Keypoints
from .pyramid import SphereFastPyramid
from .region_tracker import ValidRegionTracker
from .ring import RingLUT, build_lut
from .valid_region import ValidRegion, valid_region

__all__ = [
    "DEFAULT_RING",
    "DetectorConfig",
    "Features",
    "Keypoints",
    "RingLUT",
    "SphereFast",
    "SphereDescriptor",
    "SphereFastFeature2D",
    "SphereFastPyramid",
    "ValidRegion",
    "ValidRegionTracker",
    "valid_region",
    "detect_and_describe",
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
