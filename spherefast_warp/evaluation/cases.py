"""Evaluation cases: images with exact (synthetic) or toolbox (real) ground truth.

A :class:`Case` is one image, its camera, its true corners and the regions where the
metrics look; synthetic cases also carry a second view under a known rotation, for
repeatability. Lens classes group cases for the tables: the report's ideal lenses
(``ideal-90``, ``ideal-150``, ``ideal-190``), real fisheyes (``fisheye``), real lenses
beyond 180 degrees (``fisheye>180``) and catadioptric cameras (``catadioptric``).

Synthetic true corners count when visible and at least 4 px inside the valid image (a
corner needs its neighbourhood in the picture); room-edge corners are don't-care.

Rim cases (``borders=True``): a real camera's image ends in black, and the segment test
fires where the scene meets it. Each real set's **reference area** is the valid region
fitted to all of that set's frames (:func:`reference_area`: the image circle, and the
mirror rim and blind spot of the catadioptric camera); synthetic renders through a real
calibration are then black outside it, exactly as that camera's frames are. Every case
carries the area as ``border_area``: the rim false positives are counted against it. At a
threshold t, every data set counts only the true corners whose 9x9 neighbourhood spans more
than t grey levels (:meth:`Case.detectable`): no FAST variant can fire on the others.
The "outer" region, where the targets are set, is incidence > 60 degrees for fisheyes;
for a catadioptric camera (central blind spot, resolution growing outwards) it is the
outer half of the useful annulus, the annulus being the span of image radii of the real
set's toolbox corners.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from functools import cache
from typing import Any

import cv2
import numpy as np

from ..camera.base import CameraModel
from ..camera.equidistant import EquidistantModel
from ..errors import CalibrationWarning
from ..valid_region import valid_region
from .datasets import (
    REAL_IMAGE_SETS,
    board_region_mask,
    load_toolbox_set,
    read_gray,
    real_image_set,
    shared_datasets_dir,
)
from .metrics import mask_at
from .render import Rendered, render, rotated_view, rotation_about, translated_view
from .scenes import Scene, blocks_world, checkerboard_room, polygon_planes

SCENES = {
    "checkerboard": lambda seed: checkerboard_room(seed=seed),
    "polygons": lambda seed: polygon_planes(seed=seed),
    "blocks": lambda seed: blocks_world(seed=seed),
}


@dataclass(frozen=True)
class Cases:
    """Cases to evaluate, counted before any of them is rendered or read, so that a run
    can say "case i of N" and estimate the time left. Iterating renders them one by one."""

    count: int
    make: Callable[[], Iterator[Case]]

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[Case]:
        return self.make()


#: Real calibrations rendered through, by lens class (files under ../shared/datasets).
REAL_LENSES = {
    "fisheye": [
        "toolbox:Fisheye2",
        "vivekmudgal-fisheye-webcam/calib_results.txt",
        "jingdongzhang-fisheye-752x480/calib_results.txt",
    ],
    "fisheye>180": ["kodak-pixpro-sp360/calib_results_kodak.txt"],
    "catadioptric": ["toolbox:KaidanOmni"],
}


@dataclass(frozen=True, eq=False)
class Case:
    """One evaluation image.

    Attributes:
        name: unique label.
        lens: lens label; lens_class: class for the tables; source: scene or real set.
        model: the camera; image: ``[H, W]`` uint8.
        gt_xy: ``[N, 2]`` true corners; gt_incidence: ``[N]`` radians.
        region: ``[H, W]`` bool where detections count for precision.
        outer: ``[H, W]`` bool, the outer region of the targets.
        dont_care_xy: corners that neither count nor penalise (room edges).
        mask: ``[H, W]`` bool detection mask (catadioptric blind spot) or None.
        image2, rotation_12: second view with ``b2 = R12 @ b1`` (synthetic only).
        view1, view3: the first view and one moved by a known translation (full runs),
            whose depth maps transfer bearings between them.
        border_area: ``[H, W]`` bool, where the camera sees the scene (rim false
            positives are counted at its border); None: the whole frame, no rim.
    """

    name: str
    lens: str
    lens_class: str
    source: str
    model: CameraModel
    image: np.ndarray
    gt_xy: np.ndarray
    gt_incidence: np.ndarray
    region: np.ndarray
    outer: np.ndarray
    dont_care_xy: np.ndarray
    mask: np.ndarray | None = None
    image2: np.ndarray | None = None
    rotation_12: np.ndarray | None = None
    view1: Rendered | None = None
    view3: Rendered | None = None
    border_area: np.ndarray | None = None

    def gt_contrast(self) -> np.ndarray:
        """``[N]`` grey-level range (max - min) of each true corner's 9x9 neighbourhood."""
        return local_contrast(self.image, self.gt_xy)

    def detectable(self, threshold: int) -> Case:
        """This case with only the true corners that a FAST test at ``threshold`` can see.

        A FAST corner needs ring samples more than t away from the centre, so a corner
        whose neighbourhood spans t grey levels or less is invisible to every variant.
        """
        keep = self.gt_contrast() > threshold
        return replace(self, gt_xy=self.gt_xy[keep], gt_incidence=self.gt_incidence[keep])


def _radius_map(model: CameraModel) -> np.ndarray:
    cx, cy = model.principal_point_xy
    ys, xs = np.mgrid[0 : model.height, 0 : model.width]
    return np.hypot(xs - cx, ys - cy)


def _annulus(model: CameraModel, corners_xy: np.ndarray) -> tuple[float, float]:
    cx, cy = model.principal_point_xy
    r = np.hypot(corners_xy[:, 0] - cx, corners_xy[:, 1] - cy)
    return float(r.min()), float(r.max())


def outer_region(model: CameraModel, lens_class: str, annulus: tuple[float, float] | None):
    """The targets' outer region (see the module docstring)."""
    if lens_class == "catadioptric" and annulus is not None:
        r = _radius_map(model)
        return r > 0.5 * (annulus[0] + annulus[1])
    inc = np.nan_to_num(model.incidence_map(), nan=0.0)
    return inc > math.radians(60.0)


def _set_of(spec: str) -> str:
    """The :data:`REAL_IMAGE_SETS` name of a :data:`REAL_LENSES` entry."""
    return spec.split(":", 1)[1] if spec.startswith("toolbox:") else spec.split("/")[0]


@cache
def reference_area(set_name: str) -> np.ndarray:
    """``[H, W]`` bool: the valid region fitted to all frames of a real set (read-only)."""
    model, files = real_image_set(set_name)
    area = valid_region(model, [read_gray(f) for f in files]).area
    area.setflags(write=False)
    return area


def _load_lens(spec: str) -> tuple[str, CameraModel, tuple[float, float] | None]:
    from ..camera import load

    root = shared_datasets_dir()
    if root is None:
        raise FileNotFoundError("real lenses need the shared datasets (SPHEREFAST_DATASETS)")
    if spec.startswith("toolbox:"):
        ts = load_toolbox_set(spec.split(":", 1)[1])
        corners = np.concatenate(
            [next(iter(ts)).corners_xy]
            + [
                np.stack(
                    [
                        np.asarray(e["corners_col_1based"]) - 1,
                        np.asarray(e["corners_row_1based"]) - 1,
                    ],
                    axis=1,
                )
                for e in ts.entries
            ]
        )
        return spec.split(":", 1)[1], ts.model, _annulus(ts.model, corners)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        return spec.split("/")[0], load(root / spec), None


def lenses_for(
    quick: bool, size: int, only: tuple[str, ...] | None = None
) -> list[tuple[str, str, CameraModel, tuple | None]]:
    """``(lens, lens_class, model, annulus)`` for the suite (real ones when present).

    ``only`` keeps the lenses whose name or class is listed. A real lens's name is its
    :data:`REAL_IMAGE_SETS` entry.
    """
    out = [
        lens for lens in _all_lenses(quick, size) if not only or lens[0] in only or lens[1] in only
    ]
    return out


def _all_lenses(quick: bool, size: int) -> list[tuple[str, str, CameraModel, tuple | None]]:
    out: list[tuple[str, str, CameraModel, tuple | None]] = []
    fovs = (190,) if quick else (90, 150, 190)
    for fov in fovs:
        out.append(
            (
                f"ideal-{fov}",
                f"ideal-{fov}",
                EquidistantModel.from_fov(float(fov), (size, size)),
                None,
            )
        )
    if shared_datasets_dir() is None:
        return out
    for cls, specs in REAL_LENSES.items():
        for spec in specs[:1] if quick else specs:
            _, model, annulus = _load_lens(spec)
            out.append((_set_of(spec), cls, model, annulus))
    return out


def synthetic_cases(
    *,
    quick: bool,
    size: int = 640,
    scenes: tuple[str, ...] | None = None,
    lenses: tuple[str, ...] | None = None,
    seed: int = 0,
    borders: bool = False,
    supersample: int = 4,
) -> Cases:
    """Rendered scenes through every suite lens, each with a rotated second view.

    With ``borders``, renders through a real calibration are black outside that camera's
    :func:`reference_area` (and the catadioptric camera needs no annulus mask: its blind
    spot is black too). ``supersample=1`` renders one ray per pixel centre, as a sensor
    without an optical low-pass filter sees a sharp image: edges alias into staircases,
    where the segment test fires (the "aliased" condition of ``spherefast eval``).
    """
    names = scenes or (("checkerboard", "polygons") if quick else tuple(SCENES))
    suite_lenses = lenses_for(quick, size, lenses)
    return Cases(
        len(suite_lenses) * len(names),
        lambda: _synthetic(
            suite_lenses, names, quick=quick, seed=seed, borders=borders, supersample=supersample
        ),
    )


def _synthetic(
    suite_lenses: list[tuple[str, str, CameraModel, tuple | None]],
    names: tuple[str, ...],
    *,
    quick: bool,
    seed: int,
    borders: bool,
    supersample: int = 4,
) -> Iterator[Case]:
    rng = np.random.default_rng(seed)
    for lens, cls, model, annulus in suite_lenses:
        mask = None
        area = reference_area(lens) if borders and lens in REAL_IMAGE_SETS else None
        if cls == "catadioptric" and annulus is not None and area is None:
            r = _radius_map(model)
            mask = (r >= 0.9 * annulus[0]) & (r <= 1.05 * annulus[1])
        outer = outer_region(model, cls, annulus)
        for i, scene_name in enumerate(names):
            scene: Scene = SCENES[scene_name](seed + i)
            axis = rng.normal(size=3)
            rot0 = rotation_about(axis, rng.uniform(0, 2 * np.pi))
            opts: dict[str, Any] = dict(supersample=supersample, blur_sigma=0.7, noise_sigma=2.0)
            v1 = render(
                model,
                scene,
                rotation=rot0,
                translation=scene.camera_position,
                seed=seed + i,
                **opts,
            )
            r12 = rotation_about(rng.normal(size=3), math.radians(8.0))
            v2 = rotated_view(v1, model, scene, r12, seed=seed + i + 100, **opts)
            v3 = None
            if not quick:
                step = rng.normal(size=3)
                step *= 0.15 / np.linalg.norm(step)  # 15 cm, inside rooms of 3-6 m
                v3 = translated_view(v1, model, scene, step, seed=seed + i + 200, **opts)
            if area is not None:
                v1, v2 = _black_outside(v1, area), _black_outside(v2, area)
                v3 = None if v3 is None else _black_outside(v3, area)
            vis = v1.corners_visible & (v1.corners_kind != "edge")
            # a corner needs its neighbourhood in the picture to be one: keep true corners
            # at least DETECTABLE_MARGIN_PX inside the valid region (and the mask)
            vis &= mask_at(
                _eroded(v1.valid_mask if mask is None else v1.valid_mask & mask), v1.corners_xy
            )
            dc = v1.corners_xy[v1.corners_visible & (v1.corners_kind == "edge")]
            region = v1.valid_mask if mask is None else (v1.valid_mask & mask)
            yield Case(
                name=f"{lens}/{scene_name}",
                lens=lens,
                lens_class=cls,
                source=scene_name,
                model=model,
                image=v1.image,
                gt_xy=v1.corners_xy[vis],
                gt_incidence=v1.incidence[vis],
                region=region,
                outer=outer,
                dont_care_xy=dc,
                mask=mask,
                image2=v2.image,
                rotation_12=r12,
                view1=v1 if v3 is not None else None,
                view3=v3,
                border_area=v1.valid_mask if borders else None,
            )


def _black_outside(view: Rendered, area: np.ndarray) -> Rendered:
    """The view as the camera sees it: black outside ``area``, corners there invisible."""
    visible = view.corners_visible & mask_at(area, view.corners_xy)
    return replace(
        view,
        image=np.where(area, view.image, 0).astype(np.uint8),
        valid_mask=view.valid_mask & area,
        corners_visible=visible,
        depth=np.where(area, view.depth, np.nan),
    )


def real_cases(*, quick: bool, borders: bool = False) -> Cases:
    """The toolbox checkerboard sets (Fisheye2, KaidanOmni) with their sub-pixel corners;
    with ``borders``, also every other real image set, for its rim only (no corners)."""
    if shared_datasets_dir() is None:
        return Cases(0, lambda: iter(()))
    toolbox = [
        (set_name, cls, load_toolbox_set(set_name))
        for set_name, cls in (("Fisheye2", "fisheye"), ("KaidanOmni", "catadioptric"))
    ]
    # a rim run scores every real image: they cost a fraction of a second each
    per_set = [min(4, len(ts)) if quick and not borders else len(ts) for _, _, ts in toolbox]
    others: list[tuple[str, str, CameraModel, list]] = []
    if borders:
        for set_name, (_, calib, _, cls) in REAL_IMAGE_SETS.items():
            if calib == "toolbox":
                continue
            try:
                model, files = real_image_set(set_name)
            except FileNotFoundError:
                continue
            others.append((set_name, cls, model, files))
    count = sum(per_set) + sum(len(files) for *_, files in others)
    return Cases(count, lambda: _real(toolbox, per_set, others, borders=borders))


def _real(
    toolbox: list[tuple[str, str, Any]],
    per_set: list[int],
    others: list[tuple[str, str, CameraModel, list]],
    *,
    borders: bool,
) -> Iterator[Case]:
    for (set_name, cls, ts), keep in zip(toolbox, per_set, strict=True):
        samples = list(ts)
        corners = np.concatenate([s.corners_xy for s in samples])
        annulus = _annulus(ts.model, corners) if cls == "catadioptric" else None
        outer = outer_region(ts.model, cls, annulus)
        for s in samples[:keep]:
            yield Case(
                name=f"real-{set_name}/{s.name}",
                lens=set_name,
                lens_class=cls,
                source=f"real-{set_name}",
                model=ts.model,
                image=s.image,
                gt_xy=s.corners_xy,
                gt_incidence=ts.model.incidence(s.corners_xy),
                region=board_region_mask(s),
                outer=outer,
                dont_care_xy=np.zeros((0, 2)),
                border_area=reference_area(set_name) if borders else None,
            )
    for set_name, cls, model, files in others:
        nothing = np.zeros(model.size_hw, bool)
        for path in files:
            yield Case(
                name=f"real-{set_name}/{path.name}",
                lens=set_name,
                lens_class=cls,
                source=f"real-{set_name}",
                model=model,
                image=read_gray(path),
                gt_xy=np.zeros((0, 2)),
                gt_incidence=np.zeros(0),
                region=nothing,
                outer=nothing,
                dont_care_xy=np.zeros((0, 2)),
                border_area=reference_area(set_name),
            )


def local_contrast(image: np.ndarray, xy: np.ndarray, half: int = 4) -> np.ndarray:
    """Max - min grey level in the ``(2 half + 1)^2`` window around each position."""
    h, w = image.shape
    big = cv2.dilate(image, np.ones((2 * half + 1,) * 2, np.uint8))
    small = cv2.erode(image, np.ones((2 * half + 1,) * 2, np.uint8))
    xi = np.clip(np.rint(xy[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.rint(xy[:, 1]).astype(int), 0, h - 1)
    return big[yi, xi].astype(np.int64) - small[yi, xi].astype(np.int64)


#: True corners closer than this to the edge of the valid image are not counted.
DETECTABLE_MARGIN_PX = 4


def _eroded(mask: np.ndarray) -> np.ndarray:
    r = DETECTABLE_MARGIN_PX
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.erode(mask.astype(np.uint8), disk, borderValue=0).astype(bool)
