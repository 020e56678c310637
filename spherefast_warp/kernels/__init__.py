"""Warp kernels: ring sampling, FAST segment test and score, NMS and compaction."""

from .nms import nms_kernel
from .segment_test import LAYOUTS, score_kernel

__all__ = ["LAYOUTS", "nms_kernel", "score_kernel"]
