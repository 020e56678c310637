"""Ray-traced renders of synthetic scenes through any camera model, with exact ground truth.

Every sub-pixel sample is unprojected through ``model.unproject`` (the lens model, exactly
as the detector sees it), its ray is intersected analytically with the scene's quads
(nearest hit), shaded, and the samples of a pixel are averaged (box filter,
``supersample x supersample`` samples). Ground-truth corners are the scene's 3-D corners
projected with ``model.project``; a corner is visible when the ray towards it hits nothing
nearer than the corner itself.

Pose convention: ``rotation`` R and ``translation`` t place the camera so that a world point
X has camera coordinates ``R @ (X - t)`` (OpenCV camera frame: x right, y down, z forward);
t is the camera centre in the world frame and the rows of R are the camera axes.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..camera.base import CameraModel
from ..errors import ParameterError
from .scenes import Scene

#: Rays per processing chunk: bounds memory (~100 MB) whatever the image size.
CHUNK_RAYS = 1 << 18


@dataclass(frozen=True, eq=False)
class Rendered:
    """One rendered view and its ground truth.

    Attributes:
        image: ``[H, W]`` uint8; 0 outside the model's valid region.
        corners_xy: ``[N, 2]`` float64 projected corners, pixels (x = column, y = row).
        corners_bearing: ``[N, 3]`` unit bearings of the corners, OpenCV camera frame.
        corners_kind: ``[N]`` str labels (see :data:`scenes.CORNER_KINDS`).
        corners_visible: ``[N]`` bool: not occluded, in front of the lens' valid range,
            inside the image and on a valid pixel.
        incidence: ``[N]`` radians between each corner's ray and the optical axis.
        valid_mask: ``[H, W]`` bool, the model's valid region (pixel centres).
        depth: ``[H, W]`` float64 distance (metres) from the camera centre to the surface
            hit by each pixel centre's ray; inf where nothing is hit, NaN outside the
            valid region.
        corners_world: ``[N, 3]`` the scene's corners (world frame, metres).
        rotation: ``[3, 3]`` the camera pose R (see module docstring).
        translation: ``[3]`` the camera centre t, world frame, metres.
    """

    image: np.ndarray
    corners_xy: np.ndarray
    corners_bearing: np.ndarray
    corners_kind: np.ndarray
    corners_visible: np.ndarray
    incidence: np.ndarray
    valid_mask: np.ndarray
    depth: np.ndarray
    corners_world: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray


def cast_rays(
    scene: Scene, origin: np.ndarray, dirs: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of rays ``origin + t * dirs`` (world frame) with the scene's quads.

    Args:
        scene: the scene.
        origin: ``[3]`` ray origin (the camera centre), metres.
        dirs: ``[N, 3]`` unit ray directions, world frame.

    Returns:
        ``(t [N] metres, inf on a miss; quad index [N] int, -1 on a miss; uv [N, 2] metres
        on the hit quad)``.
    """
    n = dirs.shape[0]
    best_t = np.full(n, np.inf)
    best_q = np.full(n, -1, dtype=np.int32)
    best_uv = np.zeros((n, 2))
    candidates: dict[int, np.ndarray] = {}
    if scene.spheres.shape[0]:
        rel = scene.spheres[:, :3] - origin
        dist = np.linalg.norm(rel, axis=1)
        inside = dist <= scene.spheres[:, 3]
        safe = np.where(inside, 1.0, dist)
        cos_cone = np.sqrt(np.clip(1.0 - (scene.spheres[:, 3] / safe) ** 2, 0.0, 1.0))
        hits = dirs @ (rel / safe[:, None]).T >= cos_cone - 1e-9
        for g in range(scene.spheres.shape[0]):
            candidates[g] = np.arange(n) if inside[g] else np.flatnonzero(hits[:, g])
    everything = np.arange(n)
    for qi, quad in enumerate(scene.quads):
        normal = quad.normal
        w = origin - quad.origin
        if w @ normal <= 0:  # one-sided: the camera is behind this quad
            continue
        idx = everything if quad.group < 0 else candidates[quad.group]
        if idx.size == 0:
            continue
        proj = dirs[idx] @ np.stack([normal, quad.axis_u, quad.axis_v], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -(w @ normal) / proj[:, 0]
            s = w @ quad.axis_u + t * proj[:, 1]
            r = w @ quad.axis_v + t * proj[:, 2]
        hit = (proj[:, 0] < -1e-12) & (s >= 0) & (s <= quad.size_uv[0])
        hit &= (r >= 0) & (r <= quad.size_uv[1]) & (t < best_t[idx])
        sel = idx[hit]
        best_t[sel] = t[hit]
        best_q[sel] = qi
        best_uv[sel, 0] = s[hit]
        best_uv[sel, 1] = r[hit]
    return best_t, best_q, best_uv


def shade_rays(scene: Scene, quad_index: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Grey level (float, 0..255) of each ray's hit; ``scene.sky`` on a miss."""
    out = np.full(quad_index.shape[0], float(scene.sky))
    for qi in np.unique(quad_index[quad_index >= 0]):
        sel = quad_index == qi
        out[sel] = scene.quads[int(qi)].texture.shade(uv[sel])
    return out


def _check_pose(rotation: np.ndarray, translation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rot = np.asarray(rotation, dtype=np.float64)
    tr = np.asarray(translation, dtype=np.float64).reshape(-1)
    if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-9):
        raise ParameterError(f"rotation must be a 3x3 rotation matrix, got shape {rot.shape}")
    if np.linalg.det(rot) < 0:
        raise ParameterError("rotation has determinant -1 (a reflection, not a rotation)")
    if tr.shape != (3,) or not np.all(np.isfinite(tr)):
        raise ParameterError(f"translation must be 3 finite numbers, got {translation}")
    return rot, tr


def _check_options(supersample: int, blur: float, noise: float, vignetting: float) -> None:
    if not (isinstance(supersample, (int, np.integer)) and 1 <= supersample <= 64):
        raise ParameterError(f"supersample must be an integer in 1..64, got {supersample}")
    if not (blur >= 0 and noise >= 0):
        raise ParameterError(f"blur_sigma and noise_sigma must be >= 0, got {blur}, {noise}")
    if not 0 <= vignetting <= 1:
        raise ParameterError(f"vignetting must be in [0, 1], got {vignetting}")


def _gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    radius = int(np.ceil(3 * sigma))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    kernel = np.exp(-0.5 * (x / sigma) ** 2)
    kernel /= kernel.sum()
    padded = np.pad(image, radius, mode="edge")
    rows = np.zeros((padded.shape[0], image.shape[1]), dtype=np.float64)
    for i, k in enumerate(kernel):
        rows += k * padded[:, i : i + image.shape[1]]
    out = np.zeros(image.shape, dtype=np.float64)
    for i, k in enumerate(kernel):
        out += k * rows[i : i + image.shape[0], :]
    return out


def _project_corners(
    model: CameraModel, scene: Scene, rot: np.ndarray, tr: np.ndarray, valid_mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    world = scene.corners_world
    if world.shape[0] == 0:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, bool), np.zeros(0)
    rel = world - tr
    dist = np.linalg.norm(rel, axis=1)
    bearing = (rel / dist[:, None]) @ rot.T
    xy, ok = model.project(bearing)
    incidence = np.arccos(np.clip(bearing[:, 2], -1.0, 1.0))
    t_hit, _, _ = cast_rays(scene, tr, rel / dist[:, None])
    # The ray to a visible corner grazes the corner's own surfaces, hitting at its distance.
    ok &= t_hit >= dist * (1.0 - 1e-7) - 1e-9
    h, w = valid_mask.shape
    col, row = np.round(xy[:, 0]), np.round(xy[:, 1])
    inside = np.isfinite(xy).all(axis=1) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    ok &= inside
    ci, ri = col[inside].astype(int), row[inside].astype(int)
    ok[inside] &= valid_mask[ri, ci]
    return xy, bearing, ok, incidence


def render(
    model: CameraModel,
    scene: Scene,
    *,
    rotation: np.ndarray = np.eye(3),  # noqa: B008 -- read-only default
    translation: np.ndarray = np.zeros(3),  # noqa: B008 -- read-only default
    supersample: int = 4,
    blur_sigma: float = 0.0,
    noise_sigma: float = 0.0,
    vignetting: float = 0.0,
    seed: int = 0,
) -> Rendered:
    """Ray-trace ``scene`` through ``model`` from the pose (R, t) (see module docstring).

    Args:
        model: any camera model (unproject/project, valid region).
        scene: a :class:`~spherefast_warp.evaluation.scenes.Scene`.
        rotation: ``[3, 3]`` R; camera coordinates of world X are ``R @ (X - t)``.
        translation: ``[3]`` t, the camera centre in the world frame, metres.
        supersample: samples per pixel along each axis (box filter over the pixel).
        blur_sigma: Gaussian blur sigma in pixels (0: none), applied before noise.
        noise_sigma: Gaussian noise sigma in grey levels (0: none).
        vignetting: strength v of the falloff ``1 - v (1 - cos^4(theta / 2))`` with the
            incidence theta (a cos^4 law that stays positive beyond 180 degrees).
        seed: seeds the noise.

    Returns:
        A :class:`Rendered` view with its ground truth.

    Raises:
        ParameterError: a bad pose or option.

    Example:
        >>> from spherefast_warp import EquidistantModel
        >>> from spherefast_warp.evaluation.scenes import checkerboard_room
        >>> cam = EquidistantModel.from_fov(150.0, size_hw=(96, 96))
        >>> view = render(cam, checkerboard_room(), supersample=2)
        >>> view.image.shape, bool(view.corners_visible.any())
        ((96, 96), True)
    """
    rot, tr = _check_pose(rotation, translation)
    _check_options(supersample, blur_sigma, noise_sigma, vignetting)
    h, w = model.size_hw
    s = int(supersample)
    valid_mask = model.valid_mask()
    offsets = (np.arange(s) + 0.5) / s - 0.5
    off_y, off_x = (a.ravel() for a in np.meshgrid(offsets, offsets, indexing="ij"))
    image = np.zeros((h, w))
    depth = np.full((h, w), np.nan)
    rows_per_chunk = max(1, CHUNK_RAYS // (w * s * s))
    cols = np.arange(w, dtype=np.float64)
    for r0 in range(0, h, rows_per_chunk):
        rows = np.arange(r0, min(h, r0 + rows_per_chunk), dtype=np.float64)
        py, px = np.meshgrid(rows, cols, indexing="ij")  # [rows, W]
        sx = (px[..., None] + off_x).ravel()
        sy = (py[..., None] + off_y).ravel()
        bearings, ok = model.unproject(np.stack([sx, sy], axis=1))
        # Camera-frame ray d has world direction R^T d; as rows: d @ R.
        _, q, uv = cast_rays(scene, tr, bearings[ok] @ rot)
        values = np.zeros(sx.shape[0])
        values[ok] = shade_rays(scene, q, uv)
        image[r0 : r0 + rows.size] = values.reshape(rows.size, w, s * s).mean(axis=2)
        centre, cok = model.unproject(np.stack([px.ravel(), py.ravel()], axis=1))
        t_centre, _, _ = cast_rays(scene, tr, centre[cok] @ rot)
        block = np.full(px.size, np.nan)
        block[cok] = t_centre
        depth[r0 : r0 + rows.size] = block.reshape(rows.size, w)
    if vignetting > 0:
        theta = np.nan_to_num(model.incidence_map(), nan=0.0)
        image *= 1.0 - vignetting * (1.0 - np.cos(theta / 2.0) ** 4)
    if blur_sigma > 0:
        image = _gaussian_blur(image, blur_sigma)
    if noise_sigma > 0:
        image = image + np.random.default_rng(seed).normal(0.0, noise_sigma, image.shape)
    image[~valid_mask] = 0.0
    depth[~valid_mask] = np.nan
    xy, bearing, visible, incidence = _project_corners(model, scene, rot, tr, valid_mask)
    return Rendered(
        image=np.clip(np.round(image), 0, 255).astype(np.uint8),
        corners_xy=xy,
        corners_bearing=bearing,
        corners_kind=scene.corners_kind.copy(),
        corners_visible=visible,
        incidence=incidence,
        valid_mask=valid_mask,
        depth=depth,
        corners_world=scene.corners_world.copy(),
        rotation=rot.copy(),
        translation=tr.copy(),
    )


def render_sequence(
    model: CameraModel,
    scene: Scene,
    poses: Iterable[tuple[np.ndarray, np.ndarray]],
    **kwargs: Any,
) -> list[Rendered]:
    """Render one view per ``(rotation, translation)`` pose (e.g. a moving camera).

    ``kwargs`` go to :func:`render`; each frame's noise seed is ``seed + index``.
    """
    seed = int(kwargs.pop("seed", 0))
    return [
        render(model, scene, rotation=r, translation=t, seed=seed + i, **kwargs)
        for i, (r, t) in enumerate(poses)
    ]


def rotation_about(axis: np.ndarray | tuple[float, float, float], angle_rad: float) -> np.ndarray:
    """The ``[3, 3]`` rotation by ``angle_rad`` about ``axis`` (Rodrigues' formula).

    Raises:
        ParameterError: a zero or non-finite axis.
    """
    a = np.asarray(axis, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(a)
    if not (np.isfinite(norm) and norm > 0):
        raise ParameterError(f"rotation axis must be a non-zero finite vector, got {axis}")
    k = a / norm
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * kx + (1 - np.cos(angle_rad)) * (kx @ kx)


def rotated_view(
    view: Rendered, model: CameraModel, scene: Scene, rotation_12: np.ndarray, **kwargs: Any
) -> Rendered:
    """A second view from the same centre, rotated so that bearings map ``b2 = R12 @ b1``.

    The second camera's pose is ``(R12 @ R1, t1)``. ``kwargs`` go to :func:`render`.
    """
    rot2 = np.asarray(rotation_12, dtype=np.float64) @ view.rotation
    return render(model, scene, rotation=rot2, translation=view.translation, **kwargs)


def translated_view(
    view: Rendered, model: CameraModel, scene: Scene, offset_world: np.ndarray, **kwargs: Any
) -> Rendered:
    """A second view with the same orientation, its centre moved by ``offset_world`` (metres).

    Map view-1 points into it with :func:`transfer_bearings` and ``view.depth``.
    """
    tr2 = view.translation + np.asarray(offset_world, dtype=np.float64).reshape(3)
    return render(model, scene, rotation=view.rotation, translation=tr2, **kwargs)


def depth_at(depth: np.ndarray, pixels_xy: np.ndarray, window: int = 1) -> np.ndarray:
    """Nearest depth (metres) in the ``(2 window + 1)^2`` pixels around each position.

    Taking the minimum keeps a corner on an occluding silhouette on its foreground
    object; NaN outside the image or where the whole window is invalid.
    """
    xy = np.asarray(pixels_xy, dtype=np.float64).reshape(-1, 2)
    h, w = depth.shape
    padded = np.pad(np.nan_to_num(depth, nan=np.inf), window, constant_values=np.inf)
    col = np.round(xy[:, 0]).astype(int) + window
    row = np.round(xy[:, 1]).astype(int) + window
    out = np.full(xy.shape[0], np.nan)
    inside = (col >= window) & (col < w + window) & (row >= window) & (row < h + window)
    best = np.full(int(inside.sum()), np.inf)
    for dy in range(-window, window + 1):
        for dx in range(-window, window + 1):
            best = np.minimum(best, padded[row[inside] + dy, col[inside] + dx])
    out[inside] = np.where(np.isfinite(best), best, np.nan)
    return out


def transfer_bearings(
    bearings1: np.ndarray,
    depth1: np.ndarray,
    view1: Rendered,
    view2: Rendered,
) -> np.ndarray:
    """Bearings ``[N, 3]`` in view 2 of view-1 bearings seen at distances ``depth1`` (metres).

    ``X = t1 + R1^T (d b1)``, then ``b2 = normalise(R2 (X - t2))``; NaN where the depth is.
    """
    b1 = np.asarray(bearings1, dtype=np.float64).reshape(-1, 3)
    world = view1.translation + (np.asarray(depth1, float)[:, None] * b1) @ view1.rotation
    cam2 = (world - view2.translation) @ view2.rotation.T
    return cam2 / np.linalg.norm(cam2, axis=1, keepdims=True)
