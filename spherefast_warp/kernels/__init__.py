"""Warp kernels: ring sampling, FAST segment test and score, NMS, merge, order, bearings,
projection and the sphere descriptor."""

from .bearings import DeviceModel, bearing_func, device_model, unproject_on_device
from .fast import score_kernel
from .frame import FrameParams
from .merge import SCORE_BINS, cell_count, cell_fill, merge
from .nms import nms_kernel
from .order import ROW, bin_fill, output_kernel
from .projection import project_on_device, projection_func, projection_model
from .sampling import LAYOUTS, RingTable

__all__ = [
    "LAYOUTS",
    "ROW",
    "SCORE_BINS",
    "DeviceModel",
    "FrameParams",
    "RingTable",
    "bearing_func",
    "bin_fill",
    "cell_count",
    "cell_fill",
    "device_model",
    "merge",
    "nms_kernel",
    "output_kernel",
    "project_on_device",
    "projection_func",
    "projection_model",
    "score_kernel",
    "unproject_on_device",
]
