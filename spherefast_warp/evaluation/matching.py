"""Descriptor matching under rotations and translations, with the renderer's exact ground truth.

For every lens of the suite (:func:`~spherefast_warp.evaluation.cases.lenses_for`: the ideal
90/150/190-degree lenses and the real calibrations of the shared datasets) a textured room
(:func:`textured_room`: band-limited noise on every wall, its grain :data:`TEXEL_PX` pixels
at the lens's axis) is rendered from its centre, then
again after a camera rotation by 10, 30, 60 and 90 degrees about an axis across the view
(perpendicular to the optical axis, so that features travel between the centre and the
rim) and after a 20 cm translation (``quick``: 30 and 90 degrees, no translation, the
190-degree lens and one real lens per class). Both views are detected with the same
:class:`~spherefast_warp.detector.SphereFast` (up to :data:`MAX_KEYPOINTS`, inside the valid
region), and the *same keypoints* are described by

* ``sphere``: ours (:mod:`spherefast_warp.descriptor`);
* ``orb``: OpenCV's ORB ``compute`` on the raw image, each keypoint oriented by ORB's own
  intensity centroid (radius 15 px, :func:`ic_angles`; ``compute`` keeps given angles);
* ``orb-cube``: ORB on a perspective cube map: the six 120-degree faces rendered from the
  camera model with ``cv2.remap``, each keypoint described on the face nearest its bearing,
  oriented there the same way.

Only keypoints that every method describes count (images are padded by 32 px for ORB, so
that its border rule drops nothing). The ground truth of a view-1 keypoint is its bearing
moved by the known rotation (``b2 = R12 b1``), or by the translation with the rendered depth
(:func:`~spherefast_warp.evaluation.render.transfer_bearings`, visible when view 2's depth
agrees within 2%), projected with ``model.project``. It is *matchable* when a view-2
keypoint lies within :data:`CORRECT_PX` of that point.

* **Matching score**: the fraction of matchable keypoints whose nearest neighbour in
  Hamming distance (over all view-2 keypoints) lies within :data:`CORRECT_PX` of the truth.
* **Mean matching accuracy**: the fraction of mutual nearest neighbours that are correct.

Both are counted per incidence band of the pair (the larger incidence of its two ends:
a pair in ">60" has at least one end beyond 60 degrees).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any

import cv2
import numpy as np

from ..camera.base import CameraModel
from ..detector import SphereFast
from ..features import describe, match
from .cases import lenses_for
from .render import (
    Rendered,
    depth_at,
    render,
    rotated_view,
    rotation_about,
    transfer_bearings,
    translated_view,
)
from .scenes import Quad, Scene

#: Rotations of the second view, degrees.
ROTATIONS_DEG = (10, 30, 60, 90)
#: Translation of the second view, metres (rooms of 4 m).
TRANSLATION_M = 0.2
#: Incidence bands, degrees (the larger incidence of the pair's two ends).
BANDS_DEG = ((0, 30), (30, 60), (60, 90), (90, 180))
#: A match is correct within this distance of the true position, pixels.
CORRECT_PX = 3.0
#: Methods, in table order.
METHODS = ("sphere", "orb", "orb-cube")
#: Padding of the images given to ORB, pixels (above its edgeThreshold, 31).
ORB_PAD = 32
#: Keypoints per view.
MAX_KEYPOINTS = 1500
#: Texel of the walls' noise, pixels at the optical axis from the room's centre.
TEXEL_PX = 1.5


@dataclass(frozen=True)
class NoiseTexture:
    """Band-limited seeded noise, ``texel_m`` metres per texel, bilinear, wrapping."""

    image: np.ndarray
    texel_m: float

    def shade(self, uv: np.ndarray) -> np.ndarray:
        h, w = self.image.shape
        x = uv[:, 0] / self.texel_m
        y = uv[:, 1] / self.texel_m
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - x0, y - y0
        img = self.image

        def at(yy: np.ndarray, xx: np.ndarray) -> np.ndarray:
            return img[yy % h, xx % w]

        top = at(y0, x0) * (1 - fx) + at(y0, x0 + 1) * fx
        bottom = at(y0 + 1, x0) * (1 - fx) + at(y0 + 1, x0 + 1) * fx
        return top * (1 - fy) + bottom * fy


def _noise(rng: np.random.Generator, side: int) -> np.ndarray:
    img = np.zeros((side, side), np.float32)
    for sigma, weight in ((2.0, 1.0), (6.0, 1.5)):
        layer = cv2.GaussianBlur(rng.normal(size=(side, side)).astype(np.float32), (0, 0), sigma)
        img += weight * layer / max(float(layer.std()), 1e-9)
    return np.clip(128.0 + 40.0 * img / float(img.std()), 0.0, 255.0)


def textured_room(size_m: float = 4.0, texel_m: float = 0.025, seed: int = 0) -> Scene:
    """A cube room of side ``size_m`` (centred on the origin) whose six walls carry
    independent seeded noise (blobs of 2 and 6 texels), seen from inside."""
    rng = np.random.default_rng(seed)
    half = size_m / 2.0
    side = int(round(size_m / texel_m))
    eye = np.eye(3)
    quads = []
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        for sign in (-1.0, 1.0):
            # the normal u x v must point inwards, -sign e_k; e_i x e_j = +e_k
            u, v = (eye[j], eye[i]) if sign > 0 else (eye[i], eye[j])
            origin = -half * np.ones(3)
            origin[k] = sign * half
            tex = NoiseTexture(_noise(rng, side), texel_m)
            quads.append(Quad(origin, u, v, (size_m, size_m), tex))
    return Scene("textured_room", tuple(quads), np.zeros((0, 3)), np.zeros(0, dtype="<U4"))


# Baselines -------------------------------------------------------------------------------


@cache
def _ic_offsets(radius: int = 15) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    inside = xs**2 + ys**2 <= radius**2
    return xs[inside], ys[inside]


def ic_angles(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """ORB's intensity-centroid orientation (Rublee et al. 2011), degrees, at rounded ``xy``.

    The image must hold a 15 px margin around every position (ORB's images are padded).
    """
    dx, dy = _ic_offsets()
    xi = np.rint(xy[:, 0]).astype(int)[:, None] + dx
    yi = np.rint(xy[:, 1]).astype(int)[:, None] + dy
    vals = image[yi, xi].astype(np.float64)
    return np.degrees(np.arctan2((vals * dy).sum(1), (vals * dx).sum(1))) % 360.0


def orb_describe(image: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ORB descriptors ``[N, 32]`` and a kept mask ``[N]`` at ``xy`` (padded image)."""
    pad = cv2.copyMakeBorder(image, ORB_PAD, ORB_PAD, ORB_PAD, ORB_PAD, cv2.BORDER_CONSTANT, 0)
    p = xy + ORB_PAD
    ang = ic_angles(pad, p)
    kps = [cv2.KeyPoint(float(x), float(y), 31.0, float(a), 0, 0, i)
           for i, ((x, y), a) in enumerate(zip(p.tolist(), ang.tolist()))]  # fmt: skip
    kept, des = cv2.ORB.create(edgeThreshold=31, patchSize=31).compute(pad, kps)
    out = np.zeros((len(xy), 32), np.uint8)
    keep = np.zeros(len(xy), bool)
    if des is not None:
        idx = np.array([k.class_id for k in kept], dtype=int)
        out[idx] = des
        keep[idx] = True
    return out, keep


#: Cube faces: rotations whose rows are the face camera's axes in the lens camera frame.
_FACES = [
    np.array(r, dtype=np.float64)
    for r in (
        [[1, 0, 0], [0, 1, 0], [0, 0, 1]],  # forward
        [[-1, 0, 0], [0, 1, 0], [0, 0, -1]],  # backward
        [[0, 0, -1], [0, 1, 0], [1, 0, 0]],  # right (+x)
        [[0, 0, 1], [0, 1, 0], [-1, 0, 0]],  # left
        [[1, 0, 0], [0, 0, -1], [0, 1, 0]],  # down (+y)
        [[1, 0, 0], [0, 0, 1], [0, -1, 0]],  # up
    )
]
#: Half field of view of a cube face, degrees: wider than 45 so that every keypoint has
#: ORB's 31 px patch inside its face.
FACE_HALF_FOV_DEG = 60.0


class CubeMap:
    """Perspective cube-map rectification of one camera (``cv2.remap`` maps, built once)."""

    def __init__(self, model: CameraModel) -> None:
        self.f = float(model.focal_px)
        half = int(math.ceil(self.f * math.tan(math.radians(FACE_HALF_FOV_DEG))))
        self.size = 2 * half + 1
        self.c = float(half)
        self.model = model
        self._maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _map(self, face: int) -> tuple[np.ndarray, np.ndarray]:
        if face not in self._maps:
            ys, xs = np.mgrid[0 : self.size, 0 : self.size].astype(np.float64)
            rays = np.stack([(xs - self.c) / self.f, (ys - self.c) / self.f, np.ones_like(xs)], -1)
            cam = rays.reshape(-1, 3) @ _FACES[face]  # face frame -> lens frame
            xy, ok = self.model.project(cam)
            xy[~ok] = -1e4  # remap's border value: black
            m = xy.reshape(self.size, self.size, 2).astype(np.float32)
            self._maps[face] = (m[..., 0].copy(), m[..., 1].copy())
        return self._maps[face]

    def describe(self, image: np.ndarray, bearings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ORB on the face nearest each bearing: descriptors ``[N, 32]``, kept ``[N]``."""
        out = np.zeros((len(bearings), 32), np.uint8)
        keep = np.zeros(len(bearings), bool)
        local = np.einsum("fij,nj->nfi", np.stack(_FACES), bearings)  # [N, 6, 3]
        face = np.argmax(local[:, :, 2], axis=1)
        for f in np.unique(face):
            sel = np.flatnonzero(face == f)
            mx, my = self._map(int(f))
            img = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderValue=0)
            v = local[sel, f]
            xy = np.stack([self.f * v[:, 0] / v[:, 2], self.f * v[:, 1] / v[:, 2]], 1) + self.c
            des, ok = orb_describe(img, xy)
            out[sel], keep[sel] = des, ok
        return out, keep


# Pairs and scores --------------------------------------------------------------------------


@dataclass(frozen=True)
class Pair:
    """Two views of one lens and their ground truth: ``truth(xy1) -> (xy2 [N, 2], ok [N])``."""

    lens: str
    lens_class: str
    motion: str
    model: CameraModel
    view1: Rendered
    view2: Rendered
    truth: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def _rotation_truth(model: CameraModel, r12: np.ndarray, view2: Rendered):
    def truth(xy1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        b1, ok1 = model.unproject(xy1)
        xy2, ok2 = model.project(b1 @ r12.T)
        return xy2, ok1 & ok2 & _on(view2.valid_mask, xy2)

    return truth


def _translation_truth(model: CameraModel, v1: Rendered, v2: Rendered):
    def truth(xy1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        b1, ok1 = model.unproject(xy1)
        d1 = depth_at(v1.depth, xy1, window=0)
        b2 = transfer_bearings(b1, d1, v1, v2)
        xy2, ok2 = model.project(np.nan_to_num(b2, nan=0.0) + np.isnan(b2[:, :1]) * [0, 0, 1])
        world = v1.translation + (d1[:, None] * b1) @ v1.rotation
        dist2 = np.linalg.norm(world - v2.translation, axis=1)
        seen = np.abs(depth_at(v2.depth, xy2, window=0) - dist2) <= 0.02 * dist2
        ok = ok1 & ok2 & np.isfinite(d1) & _on(v2.valid_mask, xy2)
        return xy2, ok & seen

    return truth


def _on(mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    good = np.isfinite(xy).all(1)
    xi = np.where(good, np.rint(np.nan_to_num(xy[:, 0])), -1).astype(int)
    yi = np.where(good, np.rint(np.nan_to_num(xy[:, 1])), -1).astype(int)
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.zeros(len(xy), bool)
    out[inside] = mask[yi[inside], xi[inside]]
    return out


def pairs(*, quick: bool, size: int, lenses: tuple[str, ...] | None = None, seed: int = 0):
    """Yield ``(total, Pair)`` for every lens and motion (``total``: pairs in the run)."""
    rotations = (30, 90) if quick else ROTATIONS_DEG
    chosen = lenses_for(quick, size, lenses)
    total = len(chosen) * (len(rotations) + (0 if quick else 1))
    rng = np.random.default_rng(seed)
    opts: dict[str, Any] = dict(supersample=2, blur_sigma=0.5, noise_sigma=2.0)
    for li, (lens, cls, model, _) in enumerate(chosen):
        # the texture's grain follows the lens: a texel of TEXEL_PX pixels at the axis, 2 m
        # away (a fixed texel is a blur to a long lens and aliasing to a short one)
        scene = textured_room(texel_m=TEXEL_PX * 2.0 / model.focal_px, seed=seed + li)
        rot0 = rotation_about(rng.normal(size=3), rng.uniform(0, 2 * np.pi))
        v1 = render(model, scene, rotation=rot0, translation=scene.camera_position, **opts)
        for deg in rotations:
            phi = rng.uniform(0, 2 * np.pi)
            r12 = rotation_about((math.cos(phi), math.sin(phi), 0.0), math.radians(deg))
            v2 = rotated_view(v1, model, scene, r12, seed=deg, **opts)
            yield total, Pair(lens, cls, f"rot{deg}", model, v1, v2,
                              _rotation_truth(model, r12, v2))  # fmt: skip
        if not quick:
            step = rng.normal(size=3)
            step *= TRANSLATION_M / np.linalg.norm(step)
            v3 = translated_view(v1, model, scene, step, seed=7, **opts)
            yield total, Pair(lens, cls, "trans", model, v1, v3,
                              _translation_truth(model, v1, v3))  # fmt: skip


def _band_of(inc_deg: np.ndarray) -> np.ndarray:
    edges = [b[0] for b in BANDS_DEG[1:]]
    return np.digitize(inc_deg, edges)


def _described(pair: Pair, detector: SphereFast) -> dict[str, Any]:
    """Keypoints of both views, every method's descriptors, the common keep masks."""
    views = (pair.view1, pair.view2)
    erode = np.ones((9, 9), np.uint8)
    kps = [
        detector.detect(v.image, cv2.erode(v.valid_mask.astype(np.uint8), erode),
                        max_keypoints=MAX_KEYPOINTS)
        for v in views
    ]  # fmt: skip
    cube = _cube(pair.model)
    desc: dict[str, list[np.ndarray]] = {m: [] for m in METHODS}
    keep_all = []
    for v, k in zip(views, kps):
        f = describe(detector, v.image, k)
        sphere = np.zeros((len(k), 32), np.uint8)
        sphere[f.index] = f.descriptors
        keep = np.zeros(len(k), bool)
        keep[f.index] = True
        orb, ok_orb = orb_describe(v.image, k.xy.astype(np.float64))
        cub, ok_cube = cube.describe(v.image, k.bearings.astype(np.float64))
        keep_all.append(keep & ok_orb & ok_cube)
        for name, d in (("sphere", sphere), ("orb", orb), ("orb-cube", cub)):
            desc[name].append(d)
    xy1 = kps[0].xy[keep_all[0]].astype(np.float64)
    xy2 = kps[1].xy[keep_all[1]].astype(np.float64)
    gt, ok = pair.truth(xy1)
    kept = {m: (d[0][keep_all[0]], d[1][keep_all[1]]) for m, d in desc.items()}
    return dict(xy1=xy1, xy2=xy2, gt=gt, ok=ok, keep=keep_all, desc=kept)


def _nearest(d1: np.ndarray, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbour of each row of d1 in d2 (-1: none) and the mutual ones."""
    nn = np.full(len(d1), -1)
    mutual = np.zeros(len(d1), bool)
    if len(d1) and len(d2):
        p, _ = match(d1, d2)
        nn[p[:, 0]] = p[:, 1]
        pm, _ = match(d1, d2, cross_check=True)
        mutual[pm[:, 0]] = True
    return nn, mutual


def score_pair(pair: Pair, detector: SphereFast) -> list[dict[str, Any]]:
    """Counts per method and band for one pair (rows of the results table)."""
    r = _described(pair, detector)
    xy1, xy2, gt, ok = r["xy1"], r["xy2"], r["gt"], r["ok"]
    inc1 = np.degrees(pair.model.incidence(xy1))
    inc2 = np.degrees(pair.model.incidence(np.where(ok[:, None], gt, xy1)))
    band = _band_of(np.fmax(inc1, np.nan_to_num(inc2)))
    d = np.linalg.norm(xy2[None, :, :] - np.nan_to_num(gt)[:, None, :], axis=2)
    matchable = ok & (d.min(axis=1, initial=np.inf) <= CORRECT_PX)
    rows = []
    for name in METHODS:
        nn, mutual = _nearest(*r["desc"][name])
        correct = np.zeros(len(xy1), bool)
        has = nn >= 0
        correct[has] = ok[has] & (d[np.flatnonzero(has), nn[has]] <= CORRECT_PX)
        for b in range(len(BANDS_DEG)):
            inb = band == b
            rows.append(
                dict(
                    lens=pair.lens, lens_class=pair.lens_class, motion=pair.motion,
                    method=name, band=b, matchable=int((matchable & inb).sum()),
                    matched=int((matchable & correct & inb).sum()),
                    mutual=int((mutual & ok & inb).sum()),
                    mutual_correct=int((mutual & correct & inb).sum()),
                )
            )  # fmt: skip
    return rows


def figure(pair: Pair, detector: SphereFast, method: str) -> np.ndarray:
    """Both views side by side, ``method``'s mutual matches drawn: green correct, red wrong."""
    r = _described(pair, detector)
    nn, mutual = _nearest(*r["desc"][method])
    a, b = pair.view1.image, pair.view2.image
    canvas = cv2.cvtColor(np.concatenate([a, b], axis=1), cv2.COLOR_GRAY2BGR)
    off = np.array([a.shape[1], 0.0])
    for i in np.flatnonzero(mutual & r["ok"]):
        good = np.linalg.norm(r["xy2"][nn[i]] - r["gt"][i]) <= CORRECT_PX
        p = tuple(int(v) for v in np.rint(r["xy1"][i]))
        q = tuple(int(v) for v in np.rint(r["xy2"][nn[i]] + off))
        cv2.line(canvas, p, q, (0, 200, 0) if good else (0, 0, 230), 1, cv2.LINE_AA)
    return canvas


@cache
def _cube(model: CameraModel) -> CubeMap:
    return CubeMap(model)


def run_matching(
    *,
    quick: bool,
    size: int = 480,
    lenses: tuple[str, ...] | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Score every pair (:func:`pairs`); returns the rows of :func:`score_pair`."""
    rows: list[dict[str, Any]] = []
    detectors: dict[int, SphereFast] = {}
    for i, (total, pair) in enumerate(pairs(quick=quick, size=size, lenses=lenses)):
        if progress is not None:
            progress(f"{i + 1} of {total}: {pair.lens} {pair.motion}")
        det = detectors.get(id(pair.model))
        if det is None:
            det = detectors[id(pair.model)] = SphereFast(pair.model, device="cpu")
        rows.extend(score_pair(pair, det))
    return rows


def _sum(rows: list[dict[str, Any]], **where: Any) -> tuple[int, int, int, int]:
    sel = [r for r in rows if all(r[k] in v if isinstance(v, tuple) else r[k] == v
                                  for k, v in where.items())]  # fmt: skip
    return tuple(
        sum(r[k] for r in sel) for k in ("matchable", "matched", "mutual", "mutual_correct")
    )  # type: ignore[return-value]


def _ratio(a: int, b: int) -> float:
    return a / b if b else float("nan")


def table(rows: list[dict[str, Any]], key: str = "lens") -> str:
    """Markdown: matching score (MMA in parentheses) per ``key`` (``"lens"`` or
    ``"lens_class"``, pooled), motion, band and method."""
    bands = [f"{lo}-{hi}" if hi < 180 else f">{lo}" for lo, hi in BANDS_DEG]
    head = f"| {key.replace('_', ' ')} | motion | method | " + " | ".join(
        f"{b} deg" for b in bands
    ) + " |"  # fmt: skip
    out = [head, "|" + "---|" * (3 + len(bands))]
    seen = list(dict.fromkeys((r[key], r["motion"]) for r in rows))
    for name, motion in seen:
        for m in METHODS:
            cells = []
            for b in range(len(BANDS_DEG)):
                n, ok, mu, muc = _sum(rows, **{key: name}, motion=motion, method=m, band=b)
                cells.append(
                    "-" if n == 0 else f"{_ratio(ok, n):.2f} ({_ratio(muc, mu):.2f}) n={n}"
                )
            out.append(f"| {name} | {motion} | {m} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def summary(rows: list[dict[str, Any]]) -> str:
    """Markdown: matching score ``sphere / orb / orb-cube (n)`` per lens class (pooled),
    motion and band."""
    bands = [f"{lo}-{hi}" if hi < 180 else f">{lo}" for lo, hi in BANDS_DEG]
    out = ["| lens class | motion | " + " | ".join(f"{b} deg" for b in bands) + " |"]
    out.append("|" + "---|" * (2 + len(bands)))
    for cls, motion in dict.fromkeys((r["lens_class"], r["motion"]) for r in rows):
        cells = []
        for b in range(len(BANDS_DEG)):
            sums = [_sum(rows, lens_class=cls, motion=motion, method=m, band=b) for m in METHODS]
            n = sums[0][0]
            scores = " / ".join(f"{_ratio(s[1], s[0]):.2f}" for s in sums)
            cells.append("-" if n == 0 else f"{scores} ({n})")
        out.append(f"| {cls} | {motion} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The issue's targets per lens class, from the pooled counts.

    * rim: matching score at incidence > 60 degrees (bands 60-90 and > 90) for rotations
      of 30 degrees and more: ours >= ORB on the raw image + 0.20;
    * centre: matching score in the central band (0-30 degrees), every motion: ours >= ORB.

    ``met`` is None where no pair falls in the band (a 90-degree lens has no rim beyond 60).
    """
    out = []
    rim = tuple(f"rot{d}" for d in ROTATIONS_DEG if d >= 30)
    for cls in dict.fromkeys(r["lens_class"] for r in rows):
        for name, where, margin in (
            ("rim: >60 deg, rotations >= 30 deg", dict(band=(2, 3), motion=rim), 0.20),
            ("centre: 0-30 deg, every motion", dict(band=0), 0.0),
        ):
            ours = _sum(rows, lens_class=cls, method="sphere", **where)
            orb = _sum(rows, lens_class=cls, method="orb", **where)
            cube = _sum(rows, lens_class=cls, method="orb-cube", **where)
            a, b, c = _ratio(ours[1], ours[0]), _ratio(orb[1], orb[0]), _ratio(cube[1], cube[0])
            out.append(
                dict(lens_class=cls, target=name, n=ours[0], sphere=a, orb=b, orb_cube=c,
                     met=None if ours[0] == 0 else bool(a >= b + margin))
            )  # fmt: skip
    return out


def add_arguments(p: Any) -> None:
    p.add_argument(
        "--quick",
        action="store_true",
        help="ideal-190 and one lens per real class, rotations 30 and 90",
    )
    p.add_argument("--size", type=int, default=480, help="side of the ideal lenses' images, px")
    p.add_argument("--lenses", nargs="*", help="lens names or classes (default: all)")
    p.add_argument("--json", metavar="OUT", help="write the rows and targets as JSON")
    p.add_argument(
        "--figures",
        metavar="DIR",
        help="write match_<lens>_<motion>_<method>.png for the first lens's rot90 pair",
    )


def run(a: Any) -> int:
    import json
    import sys
    import time

    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    lenses = tuple(a.lenses) if a.lenses else None
    rows = run_matching(quick=a.quick, size=a.size, lenses=lenses, progress=progress)
    if getattr(a, "figures", None):
        from pathlib import Path

        out = Path(a.figures)
        out.mkdir(parents=True, exist_ok=True)
        for _, pair in pairs(quick=True, size=a.size, lenses=lenses):
            if pair.motion == "rot90":
                det = SphereFast(pair.model, device="cpu")
                for m in METHODS:
                    path = out / f"match_{pair.lens}_{pair.motion}_{m}.png"
                    cv2.imwrite(str(path), figure(pair, det, m))
                    progress(f"wrote {path}")
                break
    print(table(rows))
    print()
    print(summary(rows))
    print()
    res = targets(rows)
    for t in res:
        print(
            f"{t['lens_class']:>13}  {t['target']:<36} n={t['n']:<5} sphere {t['sphere']:.2f}  "
            f"orb {t['orb']:.2f}  orb-cube {t['orb_cube']:.2f}  "
            f"{'n/a (no keypoint there)' if t['met'] is None else 'MET' if t['met'] else 'missed'}"
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, "targets": res, "quick": a.quick}, f, indent=1)
    return 0
