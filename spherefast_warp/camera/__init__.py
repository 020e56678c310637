"""Camera models: pixel <-> unit bearing maps (OpenCV camera frame), and their loaders."""

from .base import CameraModel
from .double_sphere import DoubleSphereModel
from .equidistant import EquidistantModel
from .eucm import EUCMModel
from .kannala_brandt import KannalaBrandtModel
from .loaders import KNOWN_FORMATS, from_params, load
from .ocam import OCamModel
from .pinhole_radtan import PinholeRadtanModel
from .unified import UnifiedModel

__all__ = [
    "KNOWN_FORMATS",
    "CameraModel",
    "DoubleSphereModel",
    "EUCMModel",
    "EquidistantModel",
    "KannalaBrandtModel",
    "OCamModel",
    "PinholeRadtanModel",
    "UnifiedModel",
    "from_params",
    "load",
]
