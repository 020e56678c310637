"""Warp kernels: ring sampling, FAST segment test and score, NMS and compaction."""

from .nms import nms_compact
from .segment_test import score_kernel

__all__ = ["nms_compact", "score_kernel"]
