"""Calibration files of every supported format -> camera models, and their error messages.

Fixture files are written by each test from known parameters (OpenCV's own FileStorage
writes the OpenCV ones); the real Basalt file comes from ../shared/datasets.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from spherefast_warp.camera import (
    KNOWN_FORMATS,
    DoubleSphereModel,
    EUCMModel,
    KannalaBrandtModel,
    OCamModel,
    PinholeRadtanModel,
    UnifiedModel,
    from_params,
    load,
)
from spherefast_warp.errors import CalibrationError

K = np.array([[310.0, 0.0, 640.5], [0.0, 305.0, 480.25], [0.0, 0.0, 1.0]])
W, H = 1280, 960
KB_D = np.array([0.05, -0.02, 0.004, -3e-4])


def write_filestorage(path: Path, entries: dict) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in entries.items():
        fs.write(key, value)
    fs.release()
    return path


def check_k(cam, k: np.ndarray = K, size_hw: tuple[int, int] = (H, W)) -> None:
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.skew) == (
        k[0, 0],
        k[1, 1],
        k[0, 2],
        k[1, 2],
        k[0, 1],
    )
    assert cam.size_hw == size_hw


# OpenCV ---------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".yaml", ".json", ".xml"])
def test_opencv_fisheye_file_written_by_filestorage(tmp_path: Path, ext: str) -> None:
    path = write_filestorage(
        tmp_path / f"fisheye{ext}",
        {"K": K, "D": KB_D[None, :], "image_width": W, "image_height": H},
    )
    cam = load(path)
    assert isinstance(cam, KannalaBrandtModel)
    check_k(cam)
    np.testing.assert_array_equal(cam.k, KB_D)


def test_opencv_omnidir_file_as_its_calibration_sample_writes_it(tmp_path: Path) -> None:
    d = np.array([[-0.2, 0.05, 1e-3, -5e-4]])
    k = K.copy()
    k[0, 1] = 0.4  # cv2.omnidir's skew s
    path = write_filestorage(
        tmp_path / "omni.yml",
        {
            "calibration_time": "today",
            "image_width": W,
            "image_height": H,
            "flags": 0,
            "camera_matrix": k,
            "distortion_coefficients": d,
            "xi": np.array([[1.3]]),
        },
    )
    cam = load(path)
    assert isinstance(cam, UnifiedModel)
    check_k(cam, k)
    assert cam.xi == 1.3
    np.testing.assert_array_equal(cam.dist[:4], d[0])


def test_opencv_pinhole_file_with_five_coefficients(tmp_path: Path) -> None:
    d = np.array([[-0.28, 0.07, 1e-3, -1e-3, 0.01]])
    path = write_filestorage(
        tmp_path / "pinhole.yaml", {"cameraMatrix": K, "distCoeffs": d, "image_size": (W, H)}
    )
    cam = load(path)
    assert isinstance(cam, PinholeRadtanModel)
    check_k(cam)
    np.testing.assert_array_equal(cam.dist, d[0])


def test_old_opencv_yaml_header_and_model_key(tmp_path: Path) -> None:
    text = (
        "%YAML:1.0\n---\nmodel: fisheye\nimage_width: 1280\nimage_height: 960\n"
        "K: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
        "   data: [ 310., 0., 640.5, 0., 305., 480.25, 0., 0., 1. ]\n"
        "D: !!opencv-matrix\n   rows: 4\n   cols: 1\n   dt: d\n   data: [ 0., 0., 0., 0. ]\n"
    )
    (tmp_path / "old.yaml").write_text(text)
    cam = load(tmp_path / "old.yaml")
    assert isinstance(cam, KannalaBrandtModel)
    check_k(cam)


def test_plain_json_with_nested_lists(tmp_path: Path) -> None:
    path = tmp_path / "cam.json"
    path.write_text(
        json.dumps(
            {
                "model": "pinhole",
                "K": K.tolist(),
                "D": [0.1, 0.0, 0.0, 0.0],
                "width": W,
                "height": H,
            }
        )
    )
    cam = load(path)
    assert isinstance(cam, PinholeRadtanModel)  # 4 terms, but the model key says pinhole
    np.testing.assert_array_equal(cam.dist, [0.1, 0, 0, 0, 0])


@pytest.mark.parametrize(
    "dist_model, cls", [("plumb_bob", PinholeRadtanModel), ("equidistant", KannalaBrandtModel)]
)
def test_ros_camera_info_yaml(tmp_path: Path, dist_model: str, cls: type) -> None:
    n = 5 if dist_model == "plumb_bob" else 4
    coeffs = ", ".join(["0.01"] * n)
    text = (
        f"image_width: {W}\nimage_height: {H}\ncamera_name: front\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {K.ravel().tolist()}\n"
        f"distortion_model: {dist_model}\n"
        f"distortion_coefficients:\n  rows: 1\n  cols: {n}\n  data: [{coeffs}]\n"
        "rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
    )
    (tmp_path / "ost.yaml").write_text(text)
    cam = load(tmp_path / "ost.yaml")
    assert type(cam) is cls
    check_k(cam)


# Kalibr ---------------------------------------------------------------------------------

CAMCHAIN = """\
cam0:
  T_cam_imu:
  - [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975]
  - [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768]
  - [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
  distortion_model: radtan
  intrinsics: [458.654, 457.296, 367.215, 248.375]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
cam1:
  camera_model: ds
  distortion_coeffs: []
  distortion_model: none
  intrinsics: [-0.2, 0.6, 300.0, 301.0, 376.0, 240.0]
  resolution: [752, 480]
  rostopic: /cam1/image_raw  # a comment
cam2:
  camera_model: eucm
  distortion_model: none
  distortion_coeffs: []
  intrinsics: [0.62, 1.05, 320.0, 321.0, 376.0, 240.0]
  resolution: [752, 480]
cam3:
  camera_model: omni
  distortion_model: radtan
  distortion_coeffs: [-0.2, 0.05, 0.001, -0.0005]
  intrinsics: [1.3, 700.0, 702.0, 376.0, 240.0]
  resolution: [752, 480]
cam4:
  camera_model: pinhole
  distortion_model: equidistant
  distortion_coeffs: [0.05, -0.02, 0.004, -0.0003]
  intrinsics: [250.0, 251.0, 376.0, 240.0]
  resolution: [752, 480]
cam5:
  camera_model: pinhole
  distortion_model: fov
  distortion_coeffs: [0.9]
  intrinsics: [250.0, 251.0, 376.0, 240.0]
  resolution: [752, 480]
"""


@pytest.mark.parametrize(
    "camera, cls, k, lens",
    [
        (
            0,
            PinholeRadtanModel,
            (458.654, 457.296, 367.215, 248.375),
            {"dist": [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0]},
        ),
        ("cam1", DoubleSphereModel, (300, 301, 376, 240), {"xi": -0.2, "alpha": 0.6}),
        (2, EUCMModel, (320, 321, 376, 240), {"alpha": 0.62, "beta": 1.05}),
        (3, UnifiedModel, (700, 702, 376, 240), {"xi": 1.3, "dist": [-0.2, 0.05, 0.001, -0.0005]}),
        (4, KannalaBrandtModel, (250, 251, 376, 240), {"k": [0.05, -0.02, 0.004, -0.0003]}),
    ],
)
def test_kalibr_camchain(tmp_path: Path, camera, cls: type, k: tuple, lens: dict) -> None:
    (tmp_path / "camchain.yaml").write_text(CAMCHAIN)
    cam = load(tmp_path / "camchain.yaml", camera=camera)
    assert type(cam) is cls
    params = cam.params()
    assert (params["fx"], params["fy"], params["cx"], params["cy"]) == k
    for key, value in lens.items():
        np.testing.assert_array_equal(params[key], value)
    assert cam.size_hw == (480, 752)


def test_kalibr_unsupported_model_and_missing_camera(tmp_path: Path) -> None:
    path = tmp_path / "camchain.yaml"
    path.write_text(CAMCHAIN)
    with pytest.raises(CalibrationError, match=r"'pinhole-fov' of cam5 is not supported"):
        load(path, camera=5)
    with pytest.raises(CalibrationError, match=r"no camera 'cam9' \(it has \['cam0'"):
        load(path, camera=9)


# Basalt ---------------------------------------------------------------------------------


def basalt_file(path: Path, cams: list[tuple[str, dict]]) -> Path:
    value0 = {
        "T_imu_cam": [{"px": 0.0, "py": 0.0, "pz": 0.0, "qx": 0, "qy": 0, "qz": 0, "qw": 1}],
        "intrinsics": [{"camera_type": t, "intrinsics": p} for t, p in cams],
        "resolution": [[640, 480]] * len(cams),
        "vignette": [],
    }
    path.write_text(json.dumps({"value0": value0}, indent=4))
    return path


def test_real_basalt_double_sphere_file(shared_datasets: Path) -> None:
    folder = shared_datasets / "matsuren-dscamera-doublesphere"
    cam = load(folder / "calibration.json")
    assert isinstance(cam, DoubleSphereModel)
    raw = json.loads((folder / "calibration.json").read_text())["value0"]["intrinsics"][0]
    expected = raw["intrinsics"]
    assert {k: cam.params()[k] for k in expected} == expected
    assert cam.size_hw == (480, 640)
    # Every lit pixel of the real image (its image circle) is inside the valid region.
    image = cv2.imread(str(folder / "sample.jpg"), cv2.IMREAD_GRAYSCALE)
    lit = image > 20
    assert lit.mean() > 0.4
    assert not (lit & ~cam.valid_mask()).any()
    assert np.nanmax(cam.incidence_map()[lit]) > np.deg2rad(90.0)  # a > 180-degree view


@pytest.mark.parametrize(
    "kind, intr, cls",
    [
        ("kb4", {"k1": 0.05, "k2": -0.02, "k3": 0.004, "k4": -3e-4}, KannalaBrandtModel),
        ("eucm", {"alpha": 0.62, "beta": 1.05}, EUCMModel),
        ("ucm", {"alpha": 0.6}, UnifiedModel),
        ("pinhole", {}, PinholeRadtanModel),
    ],
)
def test_basalt_camera_types(tmp_path: Path, kind: str, intr: dict, cls: type) -> None:
    k = {"fx": 190.0, "fy": 191.0, "cx": 320.0, "cy": 240.0}
    path = basalt_file(
        tmp_path / "calib.json", [("ds", {**k, "xi": -0.1, "alpha": 0.6}), (kind, {**k, **intr})]
    )
    cam = load(path, camera=1)
    assert type(cam) is cls
    if kind == "ucm":  # Mei's parameters: xi = alpha / (1 - alpha), f = f_ucm / (1 - alpha)
        assert (cam.xi, cam.fx) == pytest.approx((1.5, 475.0), rel=1e-12)
    else:
        assert (cam.fx, cam.fy) == (190.0, 191.0)
    assert isinstance(load(path), DoubleSphereModel)


def test_basalt_unsupported_type_and_missing_field(tmp_path: Path) -> None:
    path = basalt_file(tmp_path / "a.json", [("fov", {"fx": 1, "fy": 1, "cx": 1, "cy": 1})])
    with pytest.raises(CalibrationError, match=r"camera_type 'fov' is not supported"):
        load(path)
    path = basalt_file(
        tmp_path / "b.json",
        [("ds", {"fx": 190.0, "fy": 190.0, "cx": 320.0, "cy": 240.0, "xi": 0.1})],
    )
    with pytest.raises(CalibrationError, match=r"b.json: Basalt ds camera 0 lacks \['alpha'\]"):
        load(path)
    with pytest.raises(CalibrationError, match=r"has 1 cameras; camera 3 asked"):
        load(path, camera=3)


# OCamCalib ------------------------------------------------------------------------------


def test_ocamcalib_text_file(tmp_path: Path) -> None:
    ocam = OCamModel([-200.0, 0.0, 1e-3], (239.5, 319.5), (1.0, 0.0, 0.0), (480, 640))
    (tmp_path / "calib_results.txt").write_text(ocam.to_text())
    cam = load(tmp_path / "calib_results.txt")
    assert isinstance(cam, OCamModel)
    assert cam.params() == ocam.params()


# One of these files has a poor inverse polynomial: OCamModel warns and refits it.
@pytest.mark.filterwarnings("ignore::spherefast_warp.errors.CalibrationWarning")
def test_real_ocamcalib_files(shared_datasets: Path) -> None:
    files = sorted((shared_datasets / "calib-files").glob("*.txt"))
    assert files
    for path in files:
        assert load(path).params() == OCamModel.from_file(path).params()


def _toolbox_json(path: Path, calibrations: dict) -> Path:
    """An OCamCalib toolbox export as the sample sets ship it (calibration_and_corners.json)."""
    path.write_text(
        json.dumps({"camera_set": "X", "image_files": [], "calibrations": calibrations})
    )
    return path


MATLAB = {
    "ss": [-200.0, 0.0, 1e-3],
    "xc": 240.5,
    "yc": 320.5,
    "c": 1.0,
    "d": 0.0,
    "e": 0.0,
    "width": 640.0,
    "height": 480.0,
}


def test_ocamcalib_toolbox_json(tmp_path: Path) -> None:
    shifted = {**MATLAB, "xc": 250.5}
    path = _toolbox_json(
        tmp_path / "calibration_and_corners.json",
        {
            "CalibData_ALL1 (plain corners)": {"ocam_model_matlab": shifted, "images": []},
            "CalibData_ALL2 (sub-pixel corners)": {"ocam_model_matlab": MATLAB, "images": []},
        },
    )
    cam = load(path)  # the sub-pixel calibration, MATLAB's 1-based centre made 0-based
    assert isinstance(cam, OCamModel) and cam.size_hw == (480, 640)
    assert cam.center_rc == (239.5, 319.5)
    assert (
        cam.params()
        == OCamModel(MATLAB["ss"], (239.5, 319.5), (1.0, 0.0, 0.0), (480, 640)).params()
    )
    assert load(path, camera="CalibData_ALL1").center_rc == (249.5, 319.5)
    with pytest.raises(CalibrationError, match=r"0 calibrations named 'Calib3'"):
        load(path, camera="Calib3")
    with pytest.raises(CalibrationError, match="holds one camera; camera 1 asked"):
        load(path, camera=1)
    broken = {
        "CalibData_ALL2": {"ocam_model_matlab": {k: v for k, v in MATLAB.items() if k != "ss"}}
    }
    with pytest.raises(
        CalibrationError, match=r"b.json: ocam_model_matlab of 'CalibData_ALL2' lacks 'ss'"
    ):
        load(_toolbox_json(tmp_path / "b.json", broken))


@pytest.mark.parametrize("name", ["Fisheye2", "KaidanOmni"])
def test_real_toolbox_json_is_the_evaluation_model(shared_datasets: Path, name: str) -> None:
    from spherefast_warp.evaluation.datasets import load_toolbox_set

    path = shared_datasets / "ocamcalib-toolbox-samples" / name / "calibration_and_corners.json"
    assert load(path).params() == load_toolbox_set(name, shared_datasets).model.params()


def test_params_json_errors(tmp_path: Path) -> None:
    (tmp_path / "bad.json").write_text('{"type": "pinhole-of-doom", "size_hw": [4, 4]}')
    with pytest.raises(CalibrationError, match="type 'pinhole-of-doom'"):
        load(tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text('{"type": "equidistant", "size_hw": [4, 4], "f": 1}')
    with pytest.raises(CalibrationError, match="broken.json: model parameters .* lack"):
        load(tmp_path / "broken.json")


# Every loaded model survives params() -> from_params() ------------------------------------


def test_loaded_models_round_trip_through_params(tmp_path: Path) -> None:
    (tmp_path / "camchain.yaml").write_text(CAMCHAIN)
    for cam_id in range(5):
        cam = load(tmp_path / "camchain.yaml", camera=cam_id)
        again = from_params(json.loads(json.dumps(cam.params())))
        assert again.fingerprint() == cam.fingerprint()
        # ... and through a params() JSON file, which load() reads too.
        (tmp_path / f"params{cam_id}.json").write_text(json.dumps(cam.params()))
        assert load(tmp_path / f"params{cam_id}.json").fingerprint() == cam.fingerprint()


def test_bad_params_raise_calibration_error() -> None:
    with pytest.raises(CalibrationError, match="unknown camera model type 'fov'"):
        from_params({"type": "fov", "size_hw": [480, 640]})
    with pytest.raises(CalibrationError, match="'eucm' lack 'beta'"):
        from_params(
            {
                "type": "eucm",
                "fx": 1,
                "fy": 1,
                "cx": 0,
                "cy": 0,
                "alpha": 0.5,
                "size_hw": [480, 640],
            }
        )
    with pytest.raises(CalibrationError, match="malformed 'ocamcalib' model parameters"):
        from_params(
            {
                "type": "ocamcalib",
                "pol": [-200.0, 0.0],
                "center_rc": 3,
                "affine": [1, 0, 0],
                "size_hw": [480, 640],
            }
        )


# Errors ---------------------------------------------------------------------------------


def test_unknown_format_lists_the_known_ones(tmp_path: Path) -> None:
    path = tmp_path / "notes.yaml"
    path.write_text("hello: world\nlist: [1, 2]\n")
    with pytest.raises(CalibrationError) as info:
        load(path)
    message = str(info.value)
    assert message.startswith(str(path))
    for fmt in KNOWN_FORMATS:
        assert fmt in message


@pytest.mark.parametrize(
    "name, content, match",
    [
        (
            "nan.json",
            {
                "K": [[np.nan, 0, 320], [0, 300, 240], [0, 0, 1]],
                "D": [0] * 4,
                "width": 640,
                "height": 480,
            },
            "K has non-finite values",
        ),
        (
            "absurd.json",
            {
                "K": [[3e7, 0, 320], [0, 3e7, 240], [0, 0, 1]],
                "D": [0] * 4,
                "width": 640,
                "height": 480,
            },
            "fx = 30000000.0 is outside",
        ),
        ("nosize.json", {"K": K.tolist(), "D": [0] * 4}, "no image size"),
        (
            "badk.json",
            {
                "K": [[300, 0, 320], [5, 300, 240], [0, 0, 1]],
                "D": [0] * 4,
                "width": 640,
                "height": 480,
            },
            r"K must be \[\[fx, s, cx\]",
        ),
        (
            "rational.json",
            {"K": K.tolist(), "D": [0.1] * 8, "width": 640, "height": 480},
            "rational / thin-prism",
        ),
        (
            "model.json",
            {"K": K.tolist(), "D": [0] * 4, "model": "fov", "width": 640, "height": 480},
            "unknown model 'fov'",
        ),
        (
            "size.json",
            {"K": K.tolist(), "D": [0] * 4, "width": 640.5, "height": 480},
            "must be integers",
        ),
    ],
)
def test_bad_files_raise_calibration_error_naming_the_file(
    tmp_path: Path, name: str, content: dict, match: str
) -> None:
    path = tmp_path / name
    path.write_text(json.dumps(content))  # json writes NaN as a bare NaN, as numpy users do
    with pytest.raises(CalibrationError, match=match) as info:
        load(path)
    assert str(info.value).startswith(str(path))


def test_unreadable_empty_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="cannot read calibration file"):
        load(tmp_path / "missing.yaml")
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(CalibrationError, match="bin.yaml: not a text file"):
        load(tmp_path / "bin.yaml")
    (tmp_path / "empty.json").write_text("")
    with pytest.raises(CalibrationError, match="empty.json: invalid JSON"):
        load(tmp_path / "empty.json")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(CalibrationError, match="top level is a list"):
        load(tmp_path / "list.yaml")
    (tmp_path / "broken.yaml").write_text("%YAML:1.0\nK: !!opencv-matrix\n  rows: [\n")
    with pytest.raises(CalibrationError, match="broken.yaml: OpenCV cannot parse it"):
        load(tmp_path / "broken.yaml")
    (tmp_path / "short.txt").write_text("5 -200 0 0.001 0 0\n")
    with pytest.raises(CalibrationError, match="short.txt: file ends after 1 data lines"):
        load(tmp_path / "short.txt")
