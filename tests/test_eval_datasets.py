"""Lenses and real data loaders (data tests skip when ../shared/datasets is absent)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from spherefast_warp import CalibrationWarning, EquidistantModel, OCamModel, ParameterError
from spherefast_warp.evaluation import datasets as ds

DATA = ds.shared_datasets_dir()
needs_data = pytest.mark.skipif(
    DATA is None, reason="no shared data sets (SPHEREFAST_DATASETS or ../shared/datasets)"
)


def test_ideal_lenses():
    out = ds.lenses(320)
    assert sorted(out) == ["equidistant-150", "equidistant-190", "equidistant-90"]
    for name, model in out.items():
        assert isinstance(model, EquidistantModel) and model.size_hw == (320, 320)
        np.testing.assert_allclose(np.rad2deg(model.max_incidence), int(name.split("-")[1]) / 2)
    with pytest.raises(ParameterError, match="size"):
        ds.lenses(8)


def test_unknown_toolbox_set():
    with pytest.raises(ParameterError, match="unknown toolbox set"):
        ds.load_toolbox_set("Nope")


def test_missing_data_folder(tmp_path):
    assert ds.real_calibrations(tmp_path) == {}
    with pytest.raises(FileNotFoundError, match="Fisheye2"):
        ds.load_toolbox_set("Fisheye2", tmp_path)


def test_dataset_location_rule(monkeypatch, tmp_path):
    monkeypatch.setenv("SPHEREFAST_DATASETS", str(tmp_path))
    assert ds.shared_datasets_dir() == tmp_path
    monkeypatch.setenv("SPHEREFAST_DATASETS", str(tmp_path / "absent"))
    assert ds.shared_datasets_dir() is None
    monkeypatch.delenv("SPHEREFAST_DATASETS")
    default = ds.shared_datasets_dir()
    assert default is None or (default.name, default.parent.name) == ("datasets", "shared")


def test_the_tests_find_data_by_the_library_rule():
    """tests/conftest.py honours SPHEREFAST_DATASETS as the README promises: same function."""
    import conftest

    assert conftest.SHARED == ds.shared_datasets_dir()


@needs_data
def test_shared_dir_holds_the_toolbox_sets():
    assert (DATA / "ocamcalib-toolbox-samples").is_dir()


@needs_data
@pytest.mark.parametrize(
    ("name", "n_images", "n_corners", "lens_class", "size_hw"),
    [
        ("Fisheye2", 16, 48, "fisheye", (480, 748)),
        ("KaidanOmni", 6, 77, "catadioptric", (480, 640)),
    ],
)
def test_toolbox_set_corners_are_zero_based(name, n_images, n_corners, lens_class, size_hw):
    tb = ds.load_toolbox_set(name)
    assert len(tb) == n_images and tb.lens_class == lens_class and tb.model.size_hw == size_hw
    raw = json.loads((tb.folder / "calibration_and_corners.json").read_text())
    key = next(k for k in raw["calibrations"] if k.startswith("CalibData_ALL2"))
    errs_expected = [e["toolbox_errMean_px"] for e in raw["calibrations"][key]["images"]]
    for sample, expected in zip(tb, errs_expected):
        assert sample.image.shape == size_hw and sample.image.dtype == np.uint8
        assert sample.corners_xy.shape == (n_corners, 2)
        # Reprojecting the toolbox's board poses through our model reproduces the
        # toolbox's own mean error: a 1-pixel (1-based) offset would add ~1 px.
        xy, ok = sample.model.project(ds.board_to_bearings(sample.corners_board, sample.board_pose))
        err = np.linalg.norm(xy - sample.corners_xy, axis=1).mean()
        assert ok.all()
        np.testing.assert_allclose(err, expected, atol=0.01)


@needs_data
def test_board_region_holds_every_corner_and_little_else():
    for sample in ds.load_toolbox_set("Fisheye2"):
        mask = ds.board_region_mask(sample)
        col, row = np.round(sample.corners_xy).astype(int).T
        assert mask[row, col].all()
        assert 0.02 < mask.mean() < 0.5
        wider = ds.board_region_mask(sample, margin_squares=1.0)
        assert wider.sum() > mask.sum() and np.all(wider[mask])


@needs_data
def test_every_real_calibration_loads():
    with pytest.warns(CalibrationWarning, match="inverse polynomial"):
        models = ds.real_calibrations()
    expected = {
        "toolbox-Fisheye2",
        "toolbox-KaidanOmni",
        "kodak-pixpro-sp360",
        "premnirmal_Homing-in-Scale-Space",
    }
    assert expected <= set(models) and len(models) >= 8
    for model in models.values():
        assert isinstance(model, OCamModel)
        cx, cy = model.principal_point_xy
        b, ok = model.unproject([[cx + 20.0, cy]])
        px, _ = model.project(b)
        assert ok.all()
        np.testing.assert_allclose(px, [[cx + 20.0, cy]], atol=1e-6)
    assert np.rad2deg(models["kodak-pixpro-sp360"].max_incidence) > 90.0
