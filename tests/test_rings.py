"""Ring geometries: the sphere cone, its projection, and the registered modes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from spherefast_warp import EquidistantModel, OCamModel
from spherefast_warp.ring import PLANAR_OFFSETS, RING_ANGLES, RING_MODES, sphere_ring

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lens() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, size_hw=(200, 240))


def test_sphere_ring_is_a_cone_of_the_given_angle():
    rng = np.random.default_rng(0)
    b = rng.normal(size=(50, 3))
    b[:, 2] = np.abs(b[:, 2])
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    alpha = rng.uniform(0.01, 0.2, size=50)
    ring = sphere_ring(b, alpha)
    np.testing.assert_allclose(np.linalg.norm(ring, axis=2), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        np.einsum("nk,nik->ni", b, ring),
        np.broadcast_to(np.cos(alpha)[:, None], (50, 16)),
        atol=1e-12,
    )
    # equally spaced around the axis: consecutive points subtend the same chord
    chords = np.linalg.norm(np.diff(ring, axis=1, append=ring[:, :1]), axis=2)
    np.testing.assert_allclose(chords, np.broadcast_to(chords[:, :1], chords.shape), atol=1e-12)


def test_constant_ring_at_the_centre_is_the_classic_radius_3_circle(lens):
    centre = np.array([lens.principal_point_xy])
    ring, ok = RING_MODES["constant"].fn(lens, centre, 3.0, 0.0)
    assert ok.all()
    offs = ring[0] - centre[0]
    np.testing.assert_allclose(np.linalg.norm(offs, axis=1), 3.0, atol=1e-6)
    # same order and start as OpenCV's circle (first point below the pixel, then towards +x)
    np.testing.assert_allclose(
        offs, 3.0 * np.stack([np.cos(RING_ANGLES), np.sin(RING_ANGLES)], 1), atol=1e-6
    )
    np.testing.assert_allclose(
        np.arctan2(offs[:, 1], offs[:, 0]),
        np.arctan2(PLANAR_OFFSETS[:, 1], PLANAR_OFFSETS[:, 0]),
        atol=0.33,
    )


def test_ocam_constant_ring_normalises_to_a0(shared_datasets):
    model = OCamModel.from_file(shared_datasets / "vivekmudgal-fisheye-webcam/calib_results.txt")
    centre = np.array([model.principal_point_xy])
    ring, ok = RING_MODES["constant"].fn(model, centre, 3.0, 0.0)
    r = np.linalg.norm(ring[0] - centre[0], axis=1)
    assert ok.all() and np.allclose(r, 3.0, atol=0.02)  # the affine is nearly identity


def test_shape_ring_keeps_mean_radius_and_lens_anisotropy(lens):
    cx, cy = lens.principal_point_xy
    pts = np.array([[cx, cy], [cx + 80.0, cy], [cx, cy + 85.0]])
    ring, ok = RING_MODES["shape"].fn(lens, pts, 3.0, 0.0)
    r = np.linalg.norm(ring - pts[:, None, :], axis=2)
    assert ok.all()
    np.testing.assert_allclose(r.mean(axis=1), 3.0, rtol=2e-3)
    # off-axis the equidistant lens compresses the tangential direction less than the
    # radial one is stretched: the ring is an ellipse, not a circle
    assert r[1].max() / r[1].min() > 1.1 and r[0].max() / r[0].min() < 1.01


def test_growing_rings_grow_off_axis(lens):
    cx, cy = lens.principal_point_xy
    pts = np.array([[cx, cy], [cx + 60.0, cy]])
    for name in ("linear", "lens"):
        mode = RING_MODES[name]
        ring, ok = mode.fn(lens, pts, 3.0, mode.default_k)
        r = np.linalg.norm(ring - pts[:, None, :], axis=2).mean(axis=1)
        assert ok.all() and r[1] > r[0] * 1.05, name


def test_the_ring_package_imports_no_warp():
    """The NumPy table builder stands left of the kernels: importing it never loads Warp."""
    code = (
        "import pathlib, sys, types\n"
        "sys.modules['warp'] = None  # any 'import warp' now raises ImportError\n"
        "pkg = types.ModuleType('spherefast_warp')  # skip the package __init__ (detector)\n"
        f"pkg.__path__ = [{str(REPO / 'spherefast_warp')!r}]\n"
        "sys.modules['spherefast_warp'] = pkg\n"
        "import spherefast_warp.ring, spherefast_warp.ring.cache_cli\n"
        "print(sorted(m for m in sys.modules if m.startswith('spherefast_warp.ring')))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "'spherefast_warp.ring.build'" in res.stdout and "kernels" not in res.stdout
