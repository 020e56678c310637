"""OCamCalib model: parsing, conventions, round trips, the inverse polynomial."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from conftest import real_calibration_files

from spherefast_warp import CalibrationError, CalibrationWarning, EquidistantModel, OCamModel


def _equidistant_as_ocam(f: float = 150.0, size_hw=(401, 501)) -> tuple[OCamModel, float]:
    """An OCamCalib model of an ideal equidistant lens: z(rho) = -rho / tan(rho / f)."""
    rho = np.linspace(1e-3, 330.0, 600)
    z = -rho / np.tan(rho / f)
    # even polynomial in rho (a1 = 0 as the toolbox enforces), fitted on a scaled variable
    s = rho.max()
    basis = np.stack([(rho / s) ** (2 * i) for i in range(8)], axis=1)
    even = np.linalg.lstsq(basis, z, rcond=None)[0] / s ** (2 * np.arange(8))
    pol = np.zeros(15)
    pol[::2] = even
    return OCamModel(pol, ((size_hw[0] - 1) / 2, (size_hw[1] - 1) / 2), (1.0, 0.0, 0.0), size_hw), f


def test_parse_writes_and_reads_back_exactly(tmp_path):
    cam = OCamModel([-250.0, 0.0, 8e-4, 1e-8], (230.25, 310.75), (1.001, 0.002, -0.001), (480, 640))
    path = tmp_path / "calib_results.txt"
    path.write_text(cam.to_text())
    back = OCamModel.from_file(path)
    np.testing.assert_array_equal(back.pol, cam.pol)
    np.testing.assert_array_equal(back.invpol, cam.invpol)
    assert back.center_rc == cam.center_rc and back.affine == cam.affine
    assert back.size_hw == (480, 640)


def test_centre_is_row_column_and_bearing_frame_is_opencv():
    # xc is the ROW: the pixel (x = yc, y = xc) is the optical axis.
    cam = OCamModel([-200.0, 0.0, 1e-3], (100.0, 300.0), (1.0, 0.0, 0.0), (240, 640))
    b, ok = cam.unproject([[300.0, 100.0], [310.0, 100.0], [300.0, 110.0]])
    assert ok.all()
    np.testing.assert_allclose(b[0], [0, 0, 1], atol=1e-12)
    assert b[1, 0] > 0 and abs(b[1, 1]) < 1e-12  # +column -> +x (right)
    assert b[2, 1] > 0 and abs(b[2, 0]) < 1e-12  # +row -> +y (down)


def test_affine_acts_on_row_col():
    cam = OCamModel([-200.0, 0.0, 1e-3], (120.0, 160.0), (1.0, 0.05, 0.0), (240, 320))
    # (u, v) = (0, 10) maps to row = c*u + d*v + xc = 120.5, col = e*u + v + yc = 170.
    px, ok = cam.project(cam.unproject([[170.0, 120.5]])[0])
    np.testing.assert_allclose(px, [[170.0, 120.5]], atol=1e-9)
    b, _ = cam.unproject([[170.0, 120.5]])
    assert abs(b[0, 1]) < 1e-12  # a pure column offset in (u, v) after undoing the affine


def test_equidistant_closed_form():
    cam, f = _equidistant_as_ocam()
    eq = EquidistantModel(f, cam.principal_point_xy, cam.size_hw, 200.0)
    rng = np.random.default_rng(0)
    pts = rng.uniform([60, 60], [440, 340], size=(500, 2))
    b1, _ = cam.unproject(pts)
    b2, _ = eq.unproject(pts)
    np.testing.assert_allclose(b1, b2, atol=1e-4)  # the polynomial fit's own error
    assert cam.focal_px == pytest.approx(f, rel=1e-3)


def test_round_trip_synthetic_and_fitted_invpol():
    cam, _ = _equidistant_as_ocam()
    assert cam.invpol_source == "fitted" and cam.invpol_error_px < 0.01
    px = cam.pixel_grid()[::37]
    b, ok = cam.unproject(px)
    back, ok2 = cam.project(b)
    assert np.max(np.abs(back - px)[ok & ok2]) < 1e-9


@pytest.mark.parametrize(
    "path", real_calibration_files(), ids=lambda p: p.parent.name + "/" + p.name
)
def test_round_trip_real_files(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        cam = OCamModel.from_file(path)
    px = cam.pixel_grid()[::13]
    b, ok = cam.unproject(px)
    back, ok2 = cam.project(b)
    assert ok.mean() > 0.9
    assert np.max(np.abs(back - px)[ok & ok2]) < 0.01
    # the inverse polynomial in use (file or refit) is good to the toolbox's tolerance
    assert cam.invpol_error_px < 0.05


def test_real_files_exist_or_skip(shared_datasets):
    assert len(real_calibration_files()) >= 6


def test_poor_inverse_polynomial_is_detected_and_refitted(shared_datasets):
    path = shared_datasets / "calib-files" / "premnirmal_Homing-in-Scale-Space.txt"
    with pytest.warns(CalibrationWarning, match="inverse polynomial is 0.6"):
        cam = OCamModel.from_file(path)
    assert cam.invpol_source == "refitted"
    assert cam.file_invpol_error_px > 0.5 and cam.invpol_error_px < 0.01


def test_toolbox_corners_reproject_with_matlab_conventions(shared_datasets):
    data = json.loads(
        (
            shared_datasets / "ocamcalib-toolbox-samples/Fisheye2/calibration_and_corners.json"
        ).read_text()
    )
    calib = next(v for k, v in data["calibrations"].items() if k.startswith("CalibData_ALL2"))
    m = calib["ocam_model_matlab"]
    cam = OCamModel.from_matlab(
        m["ss"], m["xc"], m["yc"], m["c"], m["d"], m["e"], int(m["width"]), int(m["height"])
    )
    xt = np.ravel(calib["board_points_Xt"])
    pts = np.stack([xt, np.ravel(calib["board_points_Yt"]), np.ones(xt.size)])
    for im in calib["images"][:6]:
        X = np.asarray(im["RRfin_r1_r2_t"], dtype=np.float64) @ pts  # toolbox frame
        px, ok = cam.project(np.stack([X[1], X[0], -X[2]], axis=1))  # -> OpenCV frame
        gt = np.stack(
            [np.ravel(im["corners_col_1based"]) - 1, np.ravel(im["corners_row_1based"]) - 1], axis=1
        )
        assert ok.all()
        # our world2cam reproduces the toolbox's own mean reprojection error of the image
        err = np.linalg.norm(px - gt, axis=1).mean()
        assert err == pytest.approx(im["toolbox_errMean_px"], abs=2e-3)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "expected the direct polynomial"),
        ("5 -1 0 1\n", "does not match"),
        ("2 -100 0\n2 1 2\n1 2 3\n1 0 0\n480 640\n", "centre"),
        ("2 -100 0\n2 1 2\n1 2\n1 0\n480 640\n", "affine"),
        ("2 -100 0\n2 1 2\n1 2\n1 0 0\n480\n", "image size"),
        ("2 -100 x\n", "expected numbers"),
        ("2 -100 nan\n2 1 2\n1 2\n1 0 0\n480 640\n", "non-finite"),
        ("2 100 0\n2 1 2\n1 2\n1 0 0\n480 640\n", "a0 must be negative"),
        ("2 -100 0\n2 1 2\n1 2\n1 0 0\n480 640\n7\n", "unexpected data"),
        ("2 -100 0\n2 1 2\n1 2\n1 0 0\n0 640\n", "image size must be"),
        ("2 -100 0\n2 1 2\n1 2\n1 5 0\n480 640\n", "far from identity"),
    ],
)
def test_malformed_files_raise_with_line_numbers(text, match, tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("# comment\n\n" + text)
    with pytest.raises(CalibrationError, match=match):
        OCamModel.from_file(path)


def test_error_names_the_line(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("#c\n\n2 -100 0\n\n#c\n2 1 2\n#c\n1 2 3\n")
    with pytest.raises(CalibrationError, match=r"calib.txt:8: expected the centre"):
        OCamModel.from_file(path)


def test_missing_file_is_a_calibration_error(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read"):
        OCamModel.from_file(tmp_path / "nope.txt")
