"""The matching evaluation: scene, ground truth, baselines, scores and the CLI."""

from __future__ import annotations

import json
import math
import types

import numpy as np
import pytest
from conftest import smooth_noise

from spherefast_warp import EquidistantModel, SphereFast
from spherefast_warp.evaluation import matching as mt
from spherefast_warp.evaluation.render import render, rotated_view, rotation_about


@pytest.fixture(scope="module")
def lens() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, (200, 200))


@pytest.fixture(scope="module")
def view(lens):
    return render(lens, mt.textured_room(), supersample=1, noise_sigma=1.0)


def test_textured_room_surrounds_the_camera(lens, view):
    # every valid pixel's ray hits a wall (no sky), and the walls are textured
    assert np.isfinite(view.depth[view.valid_mask]).all()
    assert view.depth[view.valid_mask].max() < 2.0 * math.sqrt(3) + 1e-6
    assert view.image[view.valid_mask].std() > 15


def test_cube_map_faces_look_where_the_lens_does(lens):
    cube = mt.CubeMap(lens)
    rng = np.random.default_rng(0)
    xy = rng.uniform(20, 180, (200, 2))
    b, ok = lens.unproject(xy)
    ok &= b[:, 2] > math.cos(math.radians(85.0))  # a face pixel's ray rounds off the rim
    local = np.einsum("fij,nj->nfi", np.stack(mt._FACES), b[ok])
    face = np.argmax(local[:, :, 2], axis=1)
    assert len(set(face.tolist())) >= 4
    for i in range(len(face)):
        v = local[i, face[i]]
        p = np.rint(cube.f * v[:2] / v[2] + cube.c).astype(int)
        mx, my = cube._map(int(face[i]))
        # within the rounding of p to a face pixel, magnified at most 2x on a face
        assert np.hypot(mx[p[1], p[0]] - xy[ok][i, 0], my[p[1], p[0]] - xy[ok][i, 1]) < 1.5


def test_ic_angles_turn_with_the_image():
    img = smooth_noise((101, 101), seed=1, blur=3.0)
    xy = np.array([[50.0, 50.0]])
    a = mt.ic_angles(img, xy)[0]
    b = mt.ic_angles(np.rot90(img).copy(), xy)[0]  # counter-clockwise on screen
    assert abs(((a - b) % 360.0) - 90.0) < 1e-6


def _pair(lens, v1, v2, r12, motion="m"):
    return mt.Pair("ideal-190", "ideal-190", motion, lens, v1, v2,
                   mt._rotation_truth(lens, r12, v2))  # fmt: skip


def test_the_same_image_matches_itself(lens, view):
    rows = mt.score_pair(_pair(lens, view, view, np.eye(3)), SphereFast(lens, device="cpu"))
    for m in mt.METHODS:
        n, ok, mutual, mutual_ok = mt._sum(rows, method=m)
        assert n > 50 and ok == n and mutual_ok == mutual == n, m


def test_a_large_rotation_favours_the_sphere_at_the_rim(lens, view):
    scene = mt.textured_room()
    r12 = rotation_about((1.0, 0.0, 0.0), math.radians(90))
    v2 = rotated_view(view, lens, scene, r12, supersample=1, noise_sigma=1.0, seed=3)
    rows = mt.score_pair(_pair(lens, view, v2, r12), SphereFast(lens, device="cpu"))
    ours = mt._sum(rows, method="sphere", band=(2, 3))
    orb = mt._sum(rows, method="orb", band=(2, 3))
    assert ours[0] == orb[0] > 20  # the same keypoints for both
    assert ours[1] / ours[0] > orb[1] / orb[0]
    assert all(r["matched"] <= r["matchable"] for r in rows)
    t = mt.targets(rows + [dict(r, motion="rot30") for r in rows])
    assert {x["target"][:3] for x in t} == {"rim", "cen"}


def test_cli_quick_writes_a_table_and_json(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(mt, "ROTATIONS_DEG", (30, 90))
    out = tmp_path / "m.json"
    args = types.SimpleNamespace(quick=True, size=160, lenses=["ideal-190"], json=str(out))
    assert mt.run(args) == 0
    text = capsys.readouterr()
    assert "| lens | motion | method |" in text.out and "1 of 2: ideal-190 rot30" in text.err
    assert "| lens class | motion | 0-30 deg |" in text.out  # the pooled summary
    data = json.loads(out.read_text())
    assert {r["method"] for r in data["rows"]} == set(mt.METHODS)
    assert {t["lens_class"] for t in data["targets"]} == {"ideal-190"}


def test_figure_draws_correct_matches_green(lens, view):
    img = mt.figure(_pair(lens, view, view, np.eye(3)), SphereFast(lens, device="cpu"), "sphere")
    assert img.shape == (200, 400, 3)
    green = (img[..., 1] == 200) & (img[..., 0] == 0) & (img[..., 2] == 0)
    red = (img[..., 2] == 230) & (img[..., 1] == 0)
    assert green.sum() > 100 and red.sum() == 0
