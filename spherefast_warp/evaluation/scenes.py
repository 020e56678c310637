"""Synthetic 3-D scenes with exact ground-truth corners, for the evaluation suite.

A scene is a set of one-sided textured rectangles ("quads") in a world frame, in metres,
plus the exact 3-D positions of the corners an ideal detector should find, each with a
``kind`` label. The world frame is the camera frame of the identity pose: x right,
y down (gravity is +y, so the floor is the face of largest y), z forward.

Three scene families, after the test scenes of the 2010 ETH ASL report "Corner
extraction in Omnidirectional Images" (checkerboards, isolated rectangles, and clutter):

* :func:`checkerboard_room` -- the camera inside a box whose walls are checkerboards:
  X-junctions (kind ``"x"``); grid points on the box edges, where two walls meet, are
  kind ``"edge"`` (neither X nor L: score them as "don't care");
* :func:`polygon_planes` -- walls of one uniform grey carrying isolated high-contrast
  rectangles (vertices: kind ``"l"``) and triangles (kind ``"tri"``);
* :func:`blocks_world` -- axis-aligned boxes of different grey levels on the floor of a
  room: box vertices (kind ``"box"``, T/Y/L/arrow junctions depending on the view) and
  room vertices (kind ``"room"``). Occlusion T-junctions between boxes are view-dependent
  and are *not* listed.

Everything here is pure NumPy and seeded (``np.random.default_rng(seed)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..errors import ParameterError

#: Corner kinds, in the order used for integer codes.
CORNER_KINDS: tuple[str, ...] = ("x", "l", "tri", "box", "room", "edge")


class Texture(Protocol):
    """A grey-level pattern on a quad: ``shade(uv [N, 2] metres) -> [N] float grey``."""

    def shade(self, uv: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Uniform:
    """A constant grey level (0..255)."""

    level: float

    def shade(self, uv: np.ndarray) -> np.ndarray:
        return np.full(uv.shape[0], float(self.level))


@dataclass(frozen=True)
class Checker:
    """A checkerboard of squares ``square_m`` wide; the square at the origin has ``levels[0]``.

    ``phase_uv`` (metres) shifts the grid so that patterns of neighbouring walls line up
    in world coordinates.
    """

    square_m: float
    levels: tuple[float, float]
    phase_uv: tuple[float, float] = (0.0, 0.0)

    def shade(self, uv: np.ndarray) -> np.ndarray:
        i = np.floor((uv[:, 0] + self.phase_uv[0]) / self.square_m)
        j = np.floor((uv[:, 1] + self.phase_uv[1]) / self.square_m)
        even = (i + j) % 2 == 0
        return np.where(even, float(self.levels[0]), float(self.levels[1]))


@dataclass(frozen=True, eq=False)
class Polygons:
    """Convex polygons (vertices ``[K, 2]`` in the quad's uv, counter-clockwise) on a
    uniform background; later polygons paint over earlier ones."""

    background: float
    polygons: tuple[tuple[np.ndarray, float], ...]

    def shade(self, uv: np.ndarray) -> np.ndarray:
        out = np.full(uv.shape[0], float(self.background))
        for verts, level in self.polygons:
            inside = np.ones(uv.shape[0], dtype=bool)
            for a, b in zip(verts, np.roll(verts, -1, axis=0)):
                edge = b - a
                inside &= edge[0] * (uv[:, 1] - a[1]) - edge[1] * (uv[:, 0] - a[0]) >= 0
            out[inside] = level
        return out


@dataclass(frozen=True, eq=False)
class Quad:
    """A one-sided rectangle ``origin + s * axis_u + r * axis_v``, ``0 <= s <= size_uv[0]``,
    ``0 <= r <= size_uv[1]`` (world frame, metres), visible from the side its normal
    ``axis_u x axis_v`` points to. ``group`` >= 0 names the object it belongs to (for
    culling by the object's bounding sphere); -1 means "never culled" (room walls)."""

    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    size_uv: tuple[float, float]
    texture: Texture
    group: int = -1

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.axis_u, self.axis_v)


@dataclass(frozen=True, eq=False)
class Scene:
    """Surfaces and ground truth of a synthetic scene (world frame, metres).

    Attributes:
        name: family name, e.g. ``"checkerboard_room"``.
        quads: the surfaces.
        corners_world: ``[N, 3]`` exact ground-truth corner positions.
        corners_kind: ``[N]`` labels from :data:`CORNER_KINDS`.
        spheres: ``[G, 4]`` bounding sphere (centre xyz, radius) of each object group.
        camera_position: a free viewpoint inside the scene (metres).
        sky: grey level of rays that hit nothing.
    """

    name: str
    quads: tuple[Quad, ...]
    corners_world: np.ndarray
    corners_kind: np.ndarray
    spheres: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    camera_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    sky: float = 0.0


def _box_faces(
    lo: np.ndarray, hi: np.ndarray, *, inward: bool
) -> list[tuple[int, float, np.ndarray, np.ndarray, np.ndarray, tuple[float, float]]]:
    """The 6 faces of an axis-aligned box as (axis, side, origin, u, v, size_uv)."""
    faces = []
    eye = np.eye(3)
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        for side in (0, 1):
            origin = lo.copy()
            origin[k] = hi[k] if side else lo[k]
            outward_pos = side == 1
            # e_i x e_j = +e_k: keep (i, j) where the wanted normal is +e_k.
            if outward_pos != inward:
                u, v, size = eye[i], eye[j], (hi[i] - lo[i], hi[j] - lo[j])
            else:
                u, v, size = eye[j], eye[i], (hi[j] - lo[j], hi[i] - lo[i])
            faces.append((k, float(origin[k]), origin, u, v, (float(size[0]), float(size[1]))))
    return faces


def _room_bounds(size_m: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    size = np.asarray(size_m, dtype=np.float64)
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise ParameterError(f"size_m must be 3 positive lengths (x, y, z) in metres, got {size_m}")
    return -size / 2.0, size / 2.0


def _check_faces(faces: int) -> None:
    if faces not in (5, 6):
        raise ParameterError(f"faces must be 5 (no ceiling) or 6, got {faces}")


def _keep_face(axis: int, side: int, faces: int) -> bool:
    # The ceiling is the face of smallest y (y points down).
    return not (faces == 5 and axis == 1 and side == 0)


def checkerboard_room(
    size_m: tuple[float, float, float] = (4.0, 3.0, 4.0),
    *,
    square_m: float = 0.25,
    faces: int = 6,
    seed: int = 0,
) -> Scene:
    """The camera inside a box whose walls are checkerboards (X-junctions).

    The room is centred on the world origin; each dimension is rounded to a whole number
    of squares so the patterns of adjacent walls meet on grid lines. Each wall draws its
    own dark (20..70) and light (180..235) grey levels.

    Args:
        size_m: room extent (x, y, z), metres.
        square_m: checker square size, metres.
        faces: 6, or 5 to leave the ceiling open (sky level 0).
        seed: seeds the per-wall grey levels.

    Returns:
        A :class:`Scene` whose interior grid points are kind ``"x"`` and whose grid points
        on the room's edges are kind ``"edge"``.

    Raises:
        ParameterError: non-positive sizes or ``faces`` not 5 or 6.

    Example:
        >>> scene = checkerboard_room((2.0, 2.0, 2.0), square_m=0.5)
        >>> int((scene.corners_kind == "x").sum())
        54
    """
    _check_faces(faces)
    if not (np.isfinite(square_m) and square_m > 0):
        raise ParameterError(f"square_m must be a positive length, got {square_m}")
    lo, hi = _room_bounds(size_m)
    n_sq = np.maximum(np.round((hi - lo) / square_m), 2)
    lo, hi = -n_sq * square_m / 2.0, n_sq * square_m / 2.0
    rng = np.random.default_rng(seed)
    quads: list[Quad] = []
    corners: dict[tuple[float, float, float], str] = {}
    for k, _, origin, u, v, size in _box_faces(lo, hi, inward=True):
        side = int(origin[k] == hi[k])
        if not _keep_face(k, side, faces):
            continue
        levels = (float(rng.uniform(20, 70)), float(rng.uniform(180, 235)))
        # World-aligned phase: the square containing world point (lo) is dark everywhere.
        phase = (float(origin @ u - lo @ u), float(origin @ v - lo @ v))
        quads.append(Quad(origin, u, v, size, Checker(square_m, levels, phase)))
        nu, nv = (int(round(s / square_m)) for s in size)
        for a in range(nu + 1):
            for b in range(nv + 1):
                p = origin + a * square_m * u + b * square_m * v
                key = tuple(np.round(p, 9))
                interior = 0 < a < nu and 0 < b < nv
                if interior:
                    corners[key] = "x"
                else:
                    corners.setdefault(key, "edge")
    pts = np.array(list(corners.keys()), dtype=np.float64)
    kinds = np.array(list(corners.values()), dtype="<U4")
    return Scene("checkerboard_room", tuple(quads), pts, kinds)


def _rotate2(pts: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return pts @ np.array([[c, s], [-s, c]])


def _random_polygon(rng: np.random.Generator, size_range: tuple[float, float]) -> np.ndarray:
    """A random rectangle or well-shaped triangle centred at 0, counter-clockwise uv."""
    lo, hi = size_range
    angle = rng.uniform(0, np.pi)
    if rng.random() < 0.6:
        w, h = rng.uniform(lo, hi, size=2)
        pts = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2.0
    else:
        # Jittered equilateral triangle: every angle stays well above 30 degrees.
        radius = rng.uniform(lo, hi) / 2.0
        phis = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3]) + rng.uniform(-0.25, 0.25, 3)
        pts = radius * np.stack([np.cos(phis), np.sin(phis)], axis=1)
    return _rotate2(pts, angle)


def polygon_planes(
    size_m: tuple[float, float, float] = (4.0, 3.0, 4.0),
    *,
    polygons_per_wall: int = 6,
    size_range_m: tuple[float, float] = (0.35, 0.8),
    background: float = 128.0,
    faces: int = 6,
    seed: int = 0,
) -> Scene:
    """Walls of one uniform grey with isolated dark or light rectangles and triangles.

    Polygons keep 0.15 m from the wall edges and from each other (bounding circles), so
    every vertex is an isolated L-corner (rectangles, the report's test pattern, kind
    ``"l"``) or wedge (triangles, kind ``"tri"``). All walls share the background level,
    so the room's own edges are invisible and carry no corners.

    Args:
        size_m: room extent (x, y, z), metres, centred on the origin.
        polygons_per_wall: how many polygons each wall tries to place (rejection sampling
            may place fewer on a small wall).
        size_range_m: polygon size range (side or circumscribed diameter), metres.
        background: grey level of the walls.
        faces: 6, or 5 to leave the ceiling open.
        seed: seeds shapes, poses and grey levels.

    Raises:
        ParameterError: bad sizes, counts or ``faces``.

    Example:
        >>> scene = polygon_planes(polygons_per_wall=2, seed=1)
        >>> sorted(set(scene.corners_kind.tolist())) <= ["l", "tri"]
        True
    """
    _check_faces(faces)
    if polygons_per_wall < 0:
        raise ParameterError(f"polygons_per_wall must be >= 0, got {polygons_per_wall}")
    if not (0 < size_range_m[0] <= size_range_m[1]):
        raise ParameterError(f"size_range_m must be 0 < lo <= hi, got {size_range_m}")
    lo, hi = _room_bounds(size_m)
    rng = np.random.default_rng(seed)
    quads, pts, kinds = [], [], []
    margin = 0.15
    for k, _, origin, u, v, size in _box_faces(lo, hi, inward=True):
        if not _keep_face(k, int(origin[k] == hi[k]), faces):
            continue
        placed: list[tuple[np.ndarray, float]] = []
        circles: list[tuple[np.ndarray, float]] = []
        for _ in range(polygons_per_wall * 30):
            if len(placed) == polygons_per_wall:
                break
            shape = _random_polygon(rng, size_range_m)
            radius = float(np.max(np.hypot(shape[:, 0], shape[:, 1])))
            span = np.array(size) - 2 * (radius + margin)
            if np.any(span <= 0):
                continue
            centre = radius + margin + rng.random(2) * span
            if any(np.hypot(*(centre - c)) < radius + r + margin for c, r in circles):
                continue
            level = float(rng.uniform(15, 45) if rng.random() < 0.5 else rng.uniform(210, 240))
            verts = shape + centre
            placed.append((verts, level))
            circles.append((centre, radius))
            quad_pts = origin + verts[:, :1] * u + verts[:, 1:] * v
            pts.extend(quad_pts)
            kinds.extend(["l" if len(verts) == 4 else "tri"] * len(verts))
        quads.append(Quad(origin, u, v, size, Polygons(background, tuple(placed))))
    corners = np.array(pts, dtype=np.float64).reshape(-1, 3)
    return Scene("polygon_planes", tuple(quads), corners, np.array(kinds, dtype="<U4"))


def blocks_world(
    size_m: tuple[float, float, float] = (6.0, 3.0, 6.0),
    *,
    n_blocks: int = 12,
    block_size_m: tuple[float, float] = (0.3, 1.2),
    camera_clearance_m: float = 0.8,
    seed: int = 0,
) -> Scene:
    """A room with axis-aligned boxes standing on its floor (clutter, T/Y/L junctions).

    Each room face has its own grey level (so the room's 8 vertices are Y-junctions, kind
    ``"room"``); each box draws its 6 face levels from a shuffled ladder 35..225 (any two
    faces differ by >= 28 grey levels), so every box vertex is a junction (kind ``"box"``).
    Footprints do not overlap and keep ``camera_clearance_m`` from the scene's camera
    position (the origin), so no box contains the camera.

    Args:
        size_m: room extent (x, y, z), metres, centred on the origin.
        n_blocks: boxes to try to place (rejection sampling may place fewer).
        block_size_m: range of each box dimension, metres.
        camera_clearance_m: horizontal distance kept between boxes and the origin.
        seed: seeds sizes, positions and grey levels.

    Raises:
        ParameterError: bad sizes or counts.

    Example:
        >>> scene = blocks_world(n_blocks=3, seed=2)
        >>> int((scene.corners_kind == "box").sum()), int((scene.corners_kind == "room").sum())
        (24, 8)
    """
    if n_blocks < 0:
        raise ParameterError(f"n_blocks must be >= 0, got {n_blocks}")
    if not (0 < block_size_m[0] <= block_size_m[1]):
        raise ParameterError(f"block_size_m must be 0 < lo <= hi, got {block_size_m}")
    lo, hi = _room_bounds(size_m)
    rng = np.random.default_rng(seed)
    ladder = np.linspace(35.0, 225.0, 6)
    room_levels = rng.permutation(np.linspace(70.0, 190.0, 6))
    quads: list[Quad] = []
    for idx, (_, _, origin, u, v, size) in enumerate(_box_faces(lo, hi, inward=True)):
        quads.append(Quad(origin, u, v, size, Uniform(float(room_levels[idx]))))
    room_vertices = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    pts, kinds = [room_vertices], ["room"] * 8
    footprints: list[tuple[np.ndarray, np.ndarray]] = []
    spheres: list[Any] = []
    gap = 0.1
    for _ in range(n_blocks * 40):
        if len(footprints) == n_blocks:
            break
        dims = rng.uniform(*block_size_m, size=3)
        dims[1] = min(dims[1], 0.9 * (hi[1] - lo[1]))
        xz_lo = np.array([lo[0], lo[2]]) + gap
        xz_hi = np.array([hi[0], hi[2]]) - gap - dims[[0, 2]]
        if np.any(xz_hi <= xz_lo):
            continue
        corner = xz_lo + rng.random(2) * (xz_hi - xz_lo)
        fp = (corner, corner + dims[[0, 2]])
        nearest = np.clip(np.zeros(2), fp[0], fp[1])
        if np.hypot(*nearest) < camera_clearance_m:
            continue
        if any(np.all(fp[0] < o[1] + gap) and np.all(o[0] < fp[1] + gap) for o in footprints):
            continue
        footprints.append(fp)
        b_lo = np.array([fp[0][0], hi[1] - dims[1], fp[0][1]])
        b_hi = np.array([fp[1][0], hi[1], fp[1][1]])
        group = len(spheres)
        spheres.append(np.r_[(b_lo + b_hi) / 2.0, np.linalg.norm(b_hi - b_lo) / 2.0])
        levels = rng.permutation(ladder) + rng.uniform(-4, 4, size=6)
        for f, (_, _, origin, u, v, size) in enumerate(_box_faces(b_lo, b_hi, inward=False)):
            quads.append(Quad(origin, u, v, size, Uniform(float(levels[f])), group=group))
        verts = np.array(
            [
                [x, y, z]
                for x in (b_lo[0], b_hi[0])
                for y in (b_lo[1], b_hi[1])
                for z in (b_lo[2], b_hi[2])
            ]
        )
        pts.append(verts)
        kinds.extend(["box"] * 8)
    return Scene(
        "blocks_world",
        tuple(quads),
        np.concatenate(pts, axis=0),
        np.array(kinds, dtype="<U4"),
        spheres=np.array(spheres, dtype=np.float64).reshape(-1, 4),
    )
