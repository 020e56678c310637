"""spherefast: FAST corners on the sphere for fisheye and omnidirectional cameras."""

from .camera import CameraModel, EquidistantModel, OCamModel
from .errors import (
    CalibrationError,
    CalibrationWarning,
    DeviceError,
    ImageShapeError,
    ParameterError,
    SphereFastError,
)

__all__ = [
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
__version__ = "0.1.0"
