"""Evaluation: synthetic scenes with exact ground truth, real data sets, and metrics.

The scenes and renderer follow the test set-up of the 2010 ETH ASL report "Corner
extraction in Omnidirectional Images" (checkerboards, isolated rectangles, clutter, seen
through 90, 150 and 190-degree lenses); see docs/evaluation-api.md.

The renderer itself is ``spherefast_warp.evaluation.render.render``: it is not re-exported
here, because a package attribute named ``render`` would shadow the ``render`` module.
"""

from .datasets import (
    CheckerboardImage,
    ToolboxSet,
    board_region_mask,
    lenses,
    load_toolbox_set,
    real_calibrations,
    shared_datasets_dir,
)
from .metrics import (
    BANDS,
    DetectionScores,
    RepeatabilityScores,
    greedy_match,
    repeatability,
    score_detections,
    top_k,
)
from .render import (
    Rendered,
    render_sequence,
    rotated_view,
    rotation_about,
    transfer_bearings,
    translated_view,
)
from .scenes import CORNER_KINDS, Scene, blocks_world, checkerboard_room, polygon_planes

__all__ = [
    "BANDS",
    "CORNER_KINDS",
    "CheckerboardImage",
    "DetectionScores",
    "Rendered",
    "RepeatabilityScores",
    "Scene",
    "ToolboxSet",
    "blocks_world",
    "board_region_mask",
    "checkerboard_room",
    "greedy_match",
    "lenses",
    "load_toolbox_set",
    "polygon_planes",
    "real_calibrations",
    "render_sequence",
    "repeatability",
    "rotated_view",
    "rotation_about",
    "score_detections",
    "shared_datasets_dir",
    "top_k",
    "transfer_bearings",
    "translated_view",
]
