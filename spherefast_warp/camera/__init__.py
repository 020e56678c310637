"""Camera models: pixel <-> unit bearing maps (OpenCV camera frame)."""

from .base import CameraModel
from .equidistant import EquidistantModel
from .ocam import OCamModel

__all__ = ["CameraModel", "EquidistantModel", "OCamModel"]
