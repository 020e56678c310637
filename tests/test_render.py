"""The synthetic renderer: exact ground truth, poses, image effects and errors."""

from __future__ import annotations

import numpy as np
import pytest

from spherefast_warp import EquidistantModel, ParameterError
from spherefast_warp.evaluation import render as rd
from spherefast_warp.evaluation.scenes import (
    Polygons,
    Quad,
    Scene,
    blocks_world,
    checkerboard_room,
    polygon_planes,
)

BG, FG = 200.0, 30.0  # grey levels of the test wall and of its dark rectangle


def _wall_scene(vertex_world: np.ndarray, side_m: float = 0.4) -> Scene:
    """A wall at x = +1 facing the origin, carrying one dark square with a vertex at
    ``vertex_world`` (extending towards +z and +y)."""
    origin = np.array([1.0, -3.0, -3.0])
    u, v = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])  # u x v = -x: faces origin
    u0, v0 = vertex_world[2] + 3.0, vertex_world[1] + 3.0
    square = np.array([[u0, v0], [u0 + side_m, v0], [u0 + side_m, v0 + side_m], [u0, v0 + side_m]])
    quad = Quad(origin, u, v, (6.0, 6.0), Polygons(BG, ((square, FG),)))
    corners = origin + square[:, :1] * u + square[:, 1:] * v
    return Scene("wall", (quad,), corners, np.array(["l"] * 4))


def _clip(poly: list[tuple[float, float]], x0: float, x1: float, y0: float, y1: float):
    """Sutherland-Hodgman clipping of a polygon by an axis-aligned rectangle."""

    def cut(pts, inside, cross):
        out = []
        for i, p in enumerate(pts):
            q = pts[i - 1]
            if inside(p):
                if not inside(q):
                    out.append(cross(q, p))
                out.append(p)
            elif inside(q):
                out.append(cross(q, p))
        return out

    def at_x(x):
        return lambda q, p: (x, q[1] + (p[1] - q[1]) * (x - q[0]) / (p[0] - q[0]))

    def at_y(y):
        return lambda q, p: (q[0] + (p[0] - q[0]) * (y - q[1]) / (p[1] - q[1]), y)

    for inside, cross in (
        (lambda p: p[0] >= x0, at_x(x0)),
        (lambda p: p[0] <= x1, at_x(x1)),
        (lambda p: p[1] >= y0, at_y(y0)),
        (lambda p: p[1] <= y1, at_y(y1)),
    ):
        poly = cut(poly, inside, cross)
        if not poly:
            return []
    return poly


def _area(poly) -> float:
    if len(poly) < 3:
        return 0.0
    p = np.asarray(poly)
    return 0.5 * abs(np.dot(p[:, 0], np.roll(p[:, 1], -1)) - np.dot(p[:, 1], np.roll(p[:, 0], -1)))


def test_corner_on_the_axis_matches_exact_sample_coverage():
    # Lines through the optical axis image as straight radial lines, so a square with a
    # vertex on the axis covers exactly the quadrant x >= cx, y >= cy near the centre.
    s = 16
    cam = EquidistantModel(60.0, (40.3, 39.65), (80, 80), 150.0)
    origin = np.array([-3.0, -3.0, 1.0])
    u, v = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])  # u x v = -z: faces origin
    square = np.array([[3.0, 3.0], [5.0, 3.0], [5.0, 5.0], [3.0, 5.0]])
    scene = Scene(
        "axis",
        (Quad(origin, u, v, (6.0, 6.0), Polygons(BG, ((square, FG),))),),
        np.array([[0.0, 0.0, 1.0]]),
        np.array(["l"]),
    )
    view = rd.render(cam, scene, supersample=s)
    offs = (np.arange(s) + 0.5) / s - 0.5
    xs, ys = np.arange(36, 45), np.arange(35, 44)
    fx = np.array([(x + offs >= 40.3).mean() for x in xs])
    fy = np.array([(y + offs >= 39.65).mean() for y in ys])
    expected = BG - (BG - FG) * fy[:, None] * fx[None, :]
    window = view.image[35:44, 36:45].astype(float)
    np.testing.assert_allclose(window, np.round(expected), atol=0.5 + 1e-9)
    # The image's own corner estimate (coverage summed along rows/columns beyond it).
    cover = (BG - view.image[35:44, 36:45].astype(float)) / (BG - FG)
    x_est = 44.5 - cover[-2:, :].sum(axis=1).mean()
    y_est = 43.5 - cover[:, -2:].sum(axis=0).mean()
    np.testing.assert_allclose(view.corners_xy[0], [40.3, 39.65], atol=1e-12)
    np.testing.assert_allclose([x_est, y_est], view.corners_xy[0], atol=0.05)


@pytest.mark.parametrize("incidence_deg", [60.0, 92.0])
def test_off_axis_corner_is_drawn_where_it_projects(incidence_deg):
    # Compare every pixel near the vertex with the exact area of the projected square
    # (densely sampled curved edges, clipped to the pixel), and find the shift of that
    # prediction that best explains the image: it must be the zero shift, within 0.05 px.
    s = 16
    cam = EquidistantModel.from_fov(190.0, size_hw=(120, 120))
    theta = np.deg2rad(incidence_deg)
    radial = np.hypot(1.0, 0.1)
    vertex = np.array([1.0, 0.1, radial / np.tan(theta)])
    scene = _wall_scene(vertex, side_m=0.3)
    view = rd.render(cam, scene, supersample=s)
    assert view.corners_visible[0]
    np.testing.assert_allclose(view.incidence[0], theta, atol=1e-12)
    cx, cy = view.corners_xy[0]
    x0, y0 = int(round(cx)) - 3, int(round(cy)) - 3
    t = np.linspace(0.0, 1.0, 400, endpoint=False)[:, None]
    c = scene.corners_world
    outline = np.concatenate([c[i] + t * (c[(i + 1) % 4] - c[i]) for i in range(4)])
    px, _ = cam.project(outline / np.linalg.norm(outline, axis=1, keepdims=True))
    lo, hi = np.array([x0 - 1.0, y0 - 1.0]), np.array([x0 + 8.0, y0 + 8.0])
    local = _clip([tuple(p) for p in px], lo[0], hi[0], lo[1], hi[1])
    cover = (BG - view.image[y0 : y0 + 7, x0 : x0 + 7].astype(float)) / (BG - FG)

    def predicted(dx: float, dy: float) -> np.ndarray:
        moved = [(p[0] + dx, p[1] + dy) for p in local]
        return np.array(
            [
                [_area(_clip(moved, x - 0.5, x + 0.5, y - 0.5, y + 0.5)) for x in range(x0, x0 + 7)]
                for y in range(y0, y0 + 7)
            ]
        )

    # Only pixels wholly inside the image circle (their four corners are valid rays).
    ys, xs = np.mgrid[y0 : y0 + 7, x0 : x0 + 7]
    full = np.ones(xs.shape, dtype=bool)
    for ox in (-0.5, 0.5):
        for oy in (-0.5, 0.5):
            pts = np.stack([xs.ravel() + ox, ys.ravel() + oy], axis=1)
            full &= cam.unproject(pts)[1].reshape(xs.shape)
    assert full.sum() >= 20
    exact = predicted(0.0, 0.0)
    assert 2.0 < exact[full].sum() < full.sum() - 2.0  # the window straddles both edges
    assert np.max(np.abs(cover - exact)[full]) < 1.0 / s + 0.5 / (BG - FG)
    shifts = np.arange(-0.15, 0.151, 0.05)
    errs = {
        (dx, dy): np.abs(cover - predicted(dx, dy))[full].mean() for dx in shifts for dy in shifts
    }
    best = min(errs, key=errs.get)
    np.testing.assert_allclose(best, (0.0, 0.0), atol=0.05 + 1e-9)


def test_ground_truth_bearings_match_projection_and_pose():
    cam = EquidistantModel.from_fov(190.0, size_hw=(160, 160))
    rot = rd.rotation_about((0.3, 1.0, 0.2), 0.7)
    tr = np.array([0.2, -0.1, 0.3])
    view = rd.render(cam, checkerboard_room(), rotation=rot, translation=tr, supersample=1)
    rel = (view.corners_world - tr) @ rot.T
    np.testing.assert_allclose(
        view.corners_bearing, rel / np.linalg.norm(rel, axis=1)[:, None], atol=1e-12
    )
    vis = view.corners_visible
    back, ok = cam.unproject(view.corners_xy[vis])
    assert ok.all() and vis.sum() > 300
    np.testing.assert_allclose(back, view.corners_bearing[vis], atol=1e-9)
    np.testing.assert_allclose(view.incidence, np.arccos(view.corners_bearing[:, 2]), atol=1e-12)


def test_occluded_box_vertices_have_something_nearer_in_front():
    cam = EquidistantModel.from_fov(190.0, size_hw=(200, 200))
    scene = blocks_world(n_blocks=8, seed=3)
    view = rd.render(cam, scene, rotation=rd.rotation_about((1, 0, 0), -0.6), supersample=1)
    box = view.corners_kind == "box"
    per_box = view.corners_visible[box].reshape(-1, 8).sum(axis=1)
    assert per_box.max() <= 7  # a convex box never shows all 8 vertices
    dist = np.linalg.norm(view.corners_world - view.translation, axis=1)
    hidden = box & ~view.corners_visible & cam.project(view.corners_bearing)[1]
    in_image = hidden & np.all((view.corners_xy > 2) & (view.corners_xy < 197), axis=1)
    assert in_image.sum() >= 5
    depth = rd.depth_at(view.depth, view.corners_xy[in_image], window=0)
    assert np.all(depth < dist[in_image] * 0.999)


def test_pure_rotation_maps_bearings_exactly():
    cam = EquidistantModel.from_fov(150.0, size_hw=(96, 96))
    scene = polygon_planes(seed=4)
    first = rd.render(cam, scene, supersample=1)
    r12 = rd.rotation_about((0.0, 1.0, 0.0), np.deg2rad(25.0))
    second = rd.rotated_view(first, cam, scene, r12, supersample=1)
    np.testing.assert_allclose(second.corners_bearing, first.corners_bearing @ r12.T, atol=1e-12)
    np.testing.assert_allclose(second.rotation, r12, atol=1e-12)


def test_translated_view_transfers_with_true_depth():
    cam = EquidistantModel.from_fov(150.0, size_hw=(96, 96))
    scene = polygon_planes(seed=5)
    first = rd.render(cam, scene, supersample=1)
    second = rd.translated_view(first, cam, scene, np.array([0.3, 0.0, 0.2]), supersample=1)
    dist = np.linalg.norm(first.corners_world - first.translation, axis=1)
    mapped = rd.transfer_bearings(first.corners_bearing, dist, first, second)
    np.testing.assert_allclose(mapped, second.corners_bearing, atol=1e-12)
    # The depth map at pixel centres is the distance of the ray's hit.
    centre = np.array([[47.5, 47.5]])
    np.testing.assert_allclose(rd.depth_at(first.depth, centre, window=0), [2.0], rtol=1e-3)


def test_vignetting_follows_the_documented_law():
    cam = EquidistantModel.from_fov(190.0, size_hw=(64, 64))
    flat = polygon_planes(polygons_per_wall=0)  # uniform grey 128 everywhere
    view = rd.render(cam, flat, supersample=1, vignetting=0.6)
    theta = cam.incidence_map()
    inner = view.valid_mask
    expected = 128.0 * (1.0 - 0.6 * (1.0 - np.cos(theta[inner] / 2.0) ** 4))
    np.testing.assert_allclose(view.image[inner], expected, atol=0.5 + 1e-9)
    assert np.all(view.image[~view.valid_mask] == 0)


def test_noise_and_blur():
    cam = EquidistantModel.from_fov(150.0, size_hw=(96, 96))
    flat = polygon_planes(polygons_per_wall=0)
    noisy = rd.render(cam, flat, supersample=1, noise_sigma=8.0, seed=1)
    inner = noisy.valid_mask
    resid = noisy.image[inner].astype(float) - 128.0
    assert abs(resid.std() - 8.0) < 0.4 and abs(resid.mean()) < 0.5
    again = rd.render(cam, flat, supersample=1, noise_sigma=8.0, seed=1)
    np.testing.assert_array_equal(noisy.image, again.image)
    scene = checkerboard_room()
    sharp = rd.render(cam, scene, supersample=2).image.astype(float)
    soft = rd.render(cam, scene, supersample=2, blur_sigma=1.5).image.astype(float)
    centre = (slice(30, 66), slice(30, 66))
    assert soft[centre].std() < 0.8 * sharp[centre].std()
    assert abs(soft[centre].mean() - sharp[centre].mean()) < 3.0


def test_render_sequence_seeds_each_frame():
    cam = EquidistantModel.from_fov(90.0, size_hw=(48, 48))
    scene = polygon_planes(polygons_per_wall=0)
    poses = [(np.eye(3), np.zeros(3))] * 2
    frames = rd.render_sequence(cam, scene, poses, supersample=1, noise_sigma=5.0, seed=7)
    assert len(frames) == 2
    assert not np.array_equal(frames[0].image, frames[1].image)
    np.testing.assert_array_equal(
        frames[1].image, rd.render(cam, scene, supersample=1, noise_sigma=5.0, seed=8).image
    )


def test_scenes_are_seeded_and_labelled():
    a, b = blocks_world(seed=1), blocks_world(seed=1)
    np.testing.assert_array_equal(a.corners_world, b.corners_world)
    assert not np.array_equal(a.corners_world, blocks_world(seed=2).corners_world)
    room = checkerboard_room((2.0, 2.0, 2.0), square_m=0.5)
    assert (room.corners_kind == "x").sum() == 6 * 9
    # Grid points on the room's surface (5**3 - 3**3) that are not inside a wall.
    assert (room.corners_kind == "edge").sum() == 5**3 - 3**3 - 6 * 9
    open_room = checkerboard_room((2.0, 2.0, 2.0), square_m=0.5, faces=5)
    assert len(open_room.quads) == 5 and (open_room.corners_kind == "x").sum() == 5 * 9


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"supersample": 0}, "supersample"),
        ({"rotation": np.diag([1.0, 1.0, -1.0])}, "reflection"),
        ({"rotation": np.ones((3, 3))}, "rotation matrix"),
        ({"translation": [0.0, np.nan, 0.0]}, "translation"),
        ({"vignetting": 1.5}, "vignetting"),
        ({"noise_sigma": -1.0}, "noise_sigma"),
    ],
)
def test_render_rejects_bad_options(kwargs, match):
    cam = EquidistantModel.from_fov(90.0, size_hw=(32, 32))
    with pytest.raises(ParameterError, match=match):
        rd.render(cam, checkerboard_room(), **kwargs)


def test_scene_and_rotation_errors():
    with pytest.raises(ParameterError, match="faces"):
        checkerboard_room(faces=4)
    with pytest.raises(ParameterError, match="size_m"):
        polygon_planes((1.0, -1.0, 1.0))
    with pytest.raises(ParameterError, match="n_blocks"):
        blocks_world(n_blocks=-1)
    with pytest.raises(ParameterError, match="axis"):
        rd.rotation_about((0.0, 0.0, 0.0), 1.0)
