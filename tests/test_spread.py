"""spread="grid" / "sphere": the device keeps exactly what a naive NumPy rule keeps.

The reference (:func:`reference_spread`) walks the untruncated detection (all survivors,
best first, which the detector gives with a budget above their number) one keypoint at a
time, counting per cell; cells come from the NumPy HEALPix index (sphere; itself checked
against ``healpy.vec2pix``, the reference implementation) or the pixel grid.
The device result with a budget K must be exactly the rows that the rule picks, in the
same order (best score first).
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from conftest import smooth_noise

from spherefast_warp import EquidistantModel, SphereFast
from spherefast_warp.camera import KannalaBrandtModel
from spherefast_warp.errors import ParameterError
from spherefast_warp.kernels.spread import cells_kernel
from spherefast_warp.kernels.spread import healpix_ring as healpix_ring_device
from spherefast_warp.spread import SpreadField, auto_cells, healpix_ring


@pytest.fixture(scope="module")
def lens() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, size_hw=(120, 160), margin_px=2.0)


def reference_spread(cells: np.ndarray, k: int) -> np.ndarray:
    """Indices (into the best-first list whose cells are ``cells``) that the rule keeps."""
    n = len(cells)
    if n <= k:
        return np.arange(n)
    c = len(set(cells.tolist()))
    q = -(-k // c)
    seen: dict[int, int] = {}
    rank = np.empty(n, np.int64)
    for i, cell in enumerate(cells.tolist()):
        rank[i] = seen.get(cell, 0)
        seen[cell] = rank[i] + 1
    if (rank < q).sum() <= k:
        kept = rank < q
        others = np.nonzero(~kept)[0]
    else:
        kept = rank < q - 1
        others = np.nonzero(rank == q - 1)[0]
    kept[others[: k - kept.sum()]] = True
    assert kept.sum() == k
    return np.nonzero(kept)[0]


def _cells(mode: str, plan, everything, size_hw) -> np.ndarray:
    if mode == "sphere":
        c = healpix_ring(plan.nside, everything.bearings)
    else:
        h, w = size_hw
        x = np.clip(everything.xy[:, 0], 0, w - 1).astype(np.int64)
        y = np.clip(everything.xy[:, 1], 0, h - 1).astype(np.int64)
        c = (y // plan.grid_px) * plan.grid_w + x // plan.grid_px
    assert c.max() < plan.ncells  # the margin holds: no cell was clamped
    return np.asarray(c)


def test_healpix_ring_matches_healpy() -> None:
    healpy = pytest.importorskip("healpy")  # in the test extra; absent on the GPU machine
    rng = np.random.default_rng(0)
    v = rng.normal(size=(20000, 3))
    # poles, the polar-cap switch at |z| = 0.99, the belt's edge at |z| = 2/3, phi = 0, pi
    special = [[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [1e-9, 0, 1]]
    for z in (0.99, 2 / 3, -2 / 3, -0.99, 0.995):
        special += [[np.sqrt(1 - z * z), 0, z], [-np.sqrt(1 - z * z), 1e-12, z]]
    v = np.concatenate([v, np.array(special, float)])
    for nside in (1, 2, 3, 7, 16, 45, 1024):
        got = healpix_ring(nside, v)
        np.testing.assert_array_equal(got, healpy.vec2pix(nside, v[:, 0], v[:, 1], v[:, 2]))


@wp.kernel
def _ring_index(nside: int, v: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = healpix_ring_device(nside, v[i])


def test_device_healpix_matches_the_numpy_index(device) -> None:
    rng = np.random.default_rng(1)
    v = rng.normal(size=(20000, 3)).astype(np.float32)
    v[:100, :2] *= 1e-3  # near the axis: the sin(theta) branch
    out = wp.zeros(len(v), dtype=wp.int32, device=device)
    vd = wp.array(v, dtype=wp.vec3, device=device)
    for nside in (1, 5, 16, 300):
        wp.launch(_ring_index, dim=len(v), inputs=[nside, vd, out], device=device)
        np.testing.assert_array_equal(out.numpy(), healpix_ring(nside, v))


@pytest.mark.parametrize("mode", ["grid", "sphere"])
def test_detection_keeps_what_the_reference_rule_keeps(mode, lens, device) -> None:
    det = SphereFast(lens, device=device)
    for seed in (1, 2):
        img = smooth_noise(lens.size_hw, seed, blur=1.2)
        everything = det.detect(img, threshold=8, max_keypoints=100000)
        n = len(everything)
        assert n > 200
        for k, cells in ((7, 0), (60, 0), (150, 12), (150, 400), (n - 1, 0), (n, 0)):
            got = det.detect(img, threshold=8, max_keypoints=k, spread=mode, spread_cells=cells)
            plan = det.spread_plan(threshold=8, max_keypoints=k, spread=mode, spread_cells=cells)
            idx = reference_spread(_cells(mode, plan, everything, lens.size_hw), k)
            assert len(got) == min(k, n) and got.total == n and got.truncated == (n > k)
            np.testing.assert_array_equal(got.pixels, everything.pixels[idx])
            np.testing.assert_array_equal(got.xy, everything.xy[idx])
            np.testing.assert_array_equal(got.scores, everything.scores[idx])
            np.testing.assert_array_equal(got.bearings, everything.bearings[idx])


def test_spread_changes_what_is_kept_and_top_is_unchanged(lens, device) -> None:
    det = SphereFast(lens, device=device)
    img = smooth_noise(lens.size_hw, 3, blur=1.2)
    top = det.detect(img, threshold=8, max_keypoints=80)
    again = det.detect(img, threshold=8, max_keypoints=80, spread="top")
    np.testing.assert_array_equal(top.pixels, again.pixels)
    sphere = det.detect(img, threshold=8, max_keypoints=80, spread="sphere")
    assert len(sphere) == len(top) == 80
    assert set(map(tuple, sphere.pixels.tolist())) != set(map(tuple, top.pixels.tolist()))
    assert (np.diff(sphere.scores) <= 0).all()  # still best score first
    # the same call after the spread ones: nothing left behind in the buffers
    np.testing.assert_array_equal(det.detect(img, threshold=8, max_keypoints=80).pixels, top.pixels)


def test_spread_sweeps_compile_nothing_and_capture_once(lens, device) -> None:
    det = SphereFast(lens, device=device)
    img = smooth_noise(lens.size_hw, 4)
    det.detect(img, spread="sphere", max_keypoints=50)
    det.detect(img, spread="grid", max_keypoints=50)
    det.detect(img, max_keypoints=50)
    sizes = cells_kernel.cache_info().currsize
    ws = det._workspace()
    graphs = dict(ws.graphs)
    for i in range(12):
        mode = ("top", "grid", "sphere")[i % 3]
        det.detect(img, spread=mode, max_keypoints=20 + 7 * i, spread_cells=(0, 5, 30)[i % 3])
    assert cells_kernel.cache_info().currsize == sizes, "a call made a kernel"
    assert ws.graphs == graphs, "a call captured a graph"
    # CUDA: one graph with the spread kernels, one without (top); CPU: none
    assert len(graphs) == (2 if det.device != "cpu" else 0)


def test_spread_is_exact_on_a_kannala_brandt_lens(device) -> None:
    kb = KannalaBrandtModel(
        fx=60.0, fy=60.0, cx=79.5, cy=59.5, k=(0.02, -0.004, 0.0, 0.0), size_hw=(120, 160)
    )
    det = SphereFast(kb, device=device)
    img = smooth_noise(kb.size_hw, 5, blur=1.2)
    everything = det.detect(img, threshold=8, max_keypoints=100000)
    got = det.detect(img, threshold=8, max_keypoints=90, spread="sphere")
    plan = det.spread_plan(threshold=8, max_keypoints=90, spread="sphere")
    idx = reference_spread(_cells("sphere", plan, everything, kb.size_hw), 90)
    np.testing.assert_array_equal(got.pixels, everything.pixels[idx])


def test_auto_cells_cover_the_view_with_the_wanted_number(lens) -> None:
    det = SphereFast(lens, device="cpu")
    field = SpreadField(lens, det.lut.mask)
    assert auto_cells(400, field.valid_pixels) == 100
    assert auto_cells(10**6, field.valid_pixels) == field.valid_pixels // 64
    for cells in (20, 100, 300):
        sphere = field.plan("sphere", cells, 400)
        grid = field.plan("grid", cells, 400)
        for plan in (sphere, grid):
            seen = field.cells_in_view(plan)
            assert 0.6 * cells <= seen <= 1.6 * cells, (plan, seen)
        # every pixel of the view has a cell the buffers hold
        ys, xs = np.nonzero(field.mask)
        b = lens.unproject(np.stack([xs, ys], 1).astype(float))[0]
        assert healpix_ring(sphere.nside, b).max() < sphere.ncells <= 12 * sphere.nside**2


def test_equal_solid_angle_of_the_field(lens) -> None:
    """A 190 degree equidistant view: the pixels' solid angles add up to its cap."""
    full = EquidistantModel.from_fov(120.0, size_hw=(200, 200))
    field = SpreadField(full, full.valid_mask())
    theta = full.max_incidence
    cap = 2 * np.pi * (1 - np.cos(theta))
    assert abs(field.solid_angle - cap) / cap < 0.02  # the circle's pixel outline


def test_sphere_spread_needs_a_device_unprojection(lens) -> None:
    class Custom(EquidistantModel):
        """A subclass: the device has no unprojection for it."""

    custom = Custom.from_fov(190.0, size_hw=lens.size_hw, margin_px=2.0)
    det = SphereFast(custom, device="cpu")
    img = smooth_noise(lens.size_hw, 6)
    with pytest.raises(ParameterError, match="device unprojection"):
        det.detect(img, spread="sphere", max_keypoints=10)
    assert len(det.detect(img, spread="grid", max_keypoints=10)) == 10


def test_bad_spread_options_are_typed_errors(lens) -> None:
    det = SphereFast(lens, device="cpu")
    img = smooth_noise(lens.size_hw, 6)
    with pytest.raises(ParameterError, match="spread"):
        det.detect(img, spread="hex")
    with pytest.raises(ParameterError, match="spread_cells"):
        det.detect(img, spread_cells=-1)


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
@pytest.mark.skipif(
    not wp.is_cpu_available(),
    reason="Warp without its CPU compiler (the staged GPU host's): the CUDA side is checked "
    "against the reference rule by test_detection_keeps_what_the_reference_rule_keeps",
)
def test_cuda_keeps_what_the_cpu_keeps(lens) -> None:
    img = smooth_noise(lens.size_hw, 7, blur=1.2)
    cpu, cuda = SphereFast(lens, device="cpu"), SphereFast(lens, device="cuda:0")
    for mode in ("top", "grid", "sphere"):
        for k in (9, 120):
            a = cpu.detect(img, threshold=8, max_keypoints=k, spread=mode)
            b = cuda.detect(img, threshold=8, max_keypoints=k, spread=mode)
            np.testing.assert_array_equal(a.pixels, b.pixels)
            np.testing.assert_array_equal(a.xy, b.xy)


def test_eval_spread_rows_and_table(tmp_path) -> None:
    from spherefast_warp.evaluation.cases import synthetic_cases
    from spherefast_warp.evaluation.spread_eval import (
        SpreadEvalConfig,
        aggregate_spread,
        evaluate_case,
        markdown_table,
        picture,
        target_lines,
    )

    config = SpreadEvalConfig(budget=60, size=200, device="cpu")
    case = next(iter(synthetic_cases(quick=True, size=200, lenses=("ideal-190",))))
    rows, kept = evaluate_case(case, config)
    assert [r["mode"] for r in rows] == ["top", "grid", "sphere"]
    by = {r["mode"]: r for r in rows}
    assert all(r["kept"] == 60 < r["corners"] for r in rows)
    # the sphere mode holds a keypoint in every own cell with a corner (60 / 4 = 15 cells,
    # fewer than the budget), top-K does not
    assert by["sphere"]["covered"] == by["sphere"]["cells"] > by["top"]["covered"]
    assert 0 < by["top"]["rot_matched"] <= min(by["top"]["rot_n1"], by["top"]["rot_n2"])
    agg = aggregate_spread(rows)
    assert [a["mode"] for a in agg] == ["top", "grid", "sphere"]
    assert agg[2]["coverage"] == 1.0
    assert "| ideal-190 | sphere |" in markdown_table(agg)
    text, ok = target_lines(agg)
    assert ok and "ideal-190: coverage sphere 1.000" in text
    png = picture(case, kept, tmp_path / "modes.png")
    assert png.stat().st_size > 1000


def test_eval_spread_command_line() -> None:
    from spherefast_warp.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["eval-spread", "--help"])
    assert exc.value.code == 0
