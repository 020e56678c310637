"""Every camera model validates its parameters when it is built (issue 17, item 5).

Absurd numbers (NaN, inf, 1e300, 1e-300, a principal point 1e4 or 1e6 px off a 640x480
image, a 1e-9-degree field of view) used to be accepted: they gave no keypoints forever,
or a ring table of several GiB and an untyped MemoryError. Each must now be a
``CalibrationError`` naming the field, its value and the sane range, through the
constructor, ``camera.from_params`` and ``camera.load`` of a written file; every real
calibration still loads; and the ring table is bounded by the image, whatever the model.
"""

from __future__ import annotations

import json
import math
import re
import tracemalloc
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import REPO

from spherefast_warp import SphereFast
from spherefast_warp.camera import (
    DoubleSphereModel,
    EquidistantModel,
    EUCMModel,
    KannalaBrandtModel,
    OCamModel,
    PinholeRadtanModel,
    UnifiedModel,
    from_params,
    load,
)
from spherefast_warp.camera.base import KMatrixModel
from spherefast_warp.errors import CalibrationError, SphereFastError
from spherefast_warp.ring.geometry import RING_MODES
from spherefast_warp.ring.radial import (
    RADIAL_STEP_PX,
    build_radial,
    radial_frame,
    table_length,
)

SIZE = [480, 640]  # (height, width); the image diagonal is 800 px
CLASSES = {
    "ocamcalib": OCamModel,
    "equidistant": EquidistantModel,
    "kannala_brandt": KannalaBrandtModel,
    "unified": UnifiedModel,
    "double_sphere": DoubleSphereModel,
    "eucm": EUCMModel,
    "pinhole_radtan": PinholeRadtanModel,
}


def kmat(fx: float, fy: float, cx: float, cy: float) -> dict:
    return {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "size_hw": SIZE}


#: A valid model of each kind, as its params() (the constructor's keyword arguments).
BASE = {
    "ocamcalib": {
        "pol": [-200.0, 0.0, 1e-3],
        "center_rc": [239.5, 319.5],
        "affine": [1.0, 0.0, 0.0],
        "size_hw": SIZE,
    },
    "equidistant": {"f": 150.0, "center_xy": [319.5, 239.5], "size_hw": SIZE, "fov_deg": 190.0},
    "kannala_brandt": {**kmat(190.0, 190.5, 320.3, 240.1), "k": [0.02, -0.01, 0.003, -5e-4]},
    "unified": {**kmat(500.0, 502.0, 321.0, 241.0), "xi": 1.3, "dist": [-0.2, 0.05, 1e-3, 0.0]},
    "double_sphere": {**kmat(122.55, 121.79, 318.86, 235.74), "xi": -0.022, "alpha": 0.563},
    "eucm": {**kmat(160.0, 161.0, 320.0, 240.0), "alpha": 0.62, "beta": 1.05},
    "pinhole_radtan": {**kmat(400.0, 401.0, 320.0, 240.0), "dist": [-0.28, 0.07, 0.0, 0.0, 0.01]},
}
K_KINDS = ("kannala_brandt", "unified", "double_sphere", "eucm", "pinhole_radtan")
FOCAL = "[0.8, 800000] (px: 0.001 .. 1000 x the image diagonal of 800 px)"
PP = "(px: within one image width / height of the image)"
CX, CY = f"[-640, 1280] {PP}", f"[-480, 960] {PP}"
A0 = "[-800000, -0.8] (px: -a0 is 0.001 .. 1000 x the image diagonal of 800 px)"
SIZE_MSG = "image size must be two integers (height, width) in [1, 65535] px; the "
NOTHING = "lies inside the valid field of view of this {cls}"


def outside(field: str, value: float, span: str) -> str:
    return re.escape(f"{field} = {value} is outside the sane range {span}")


def not_finite(field: str, value: float, span: str) -> str:
    return re.escape(f"{field} must be finite, got {value}; the sane range is {span}")


def no_coverage(kind: str) -> str:
    return "no pixel of the 640x480 image " + re.escape(NOTHING.format(cls=CLASSES[kind].__name__))


def k_cases(kind: str) -> list[tuple[str, dict, str]]:
    """The K-matrix errors every parametric model shares."""
    return [
        (kind, {"fx": math.nan}, not_finite("fx", math.nan, FOCAL)),
        (kind, {"fx": math.inf}, not_finite("fx", math.inf, FOCAL)),
        (kind, {"fy": 1e300}, outside("fy", 1e300, FOCAL)),
        (kind, {"fx": 1e-300}, outside("fx", 1e-300, FOCAL)),
        (kind, {"fx": -190.0}, outside("fx", -190.0, FOCAL)),
        (kind, {"cx": 1e4}, outside("cx", 1e4, CX)),
        (kind, {"cx": 1e6}, outside("cx", 1e6, CX)),
        (kind, {"cy": -1e4}, outside("cy", -1e4, CY)),
        (kind, {"cy": 1e6}, outside("cy", 1e6, CY)),
        (kind, {"size_hw": [0, 640]}, re.escape(SIZE_MSG + "height is 0")),
        (kind, {"size_hw": [480, -640]}, re.escape(SIZE_MSG + "width is -640")),
        (kind, {"size_hw": [480, 70000]}, re.escape(SIZE_MSG + "width is 70000")),
    ]


COL = "center_rc[1] (yc, the column)"
ROW = "center_rc[0] (xc, the row)"
TERM2 = "[-1250, 1250] (|a2| D^2 <= 1e+06 D, D = 800 px the image diagonal)"
CASES = [
    # OCamCalib: a0 is minus the focal length; the centre is (row, column)
    ("ocamcalib", {"pol": [math.nan, 0.0, 1e-3]}, not_finite("a0", math.nan, A0)),
    ("ocamcalib", {"pol": [-math.inf, 0.0, 1e-3]}, not_finite("a0", -math.inf, A0)),
    ("ocamcalib", {"pol": [-1e300, 0.0, 1e-3]}, outside("a0", -1e300, A0)),
    ("ocamcalib", {"pol": [-1e-300, 0.0, 1e-3]}, outside("a0", -1e-300, A0)),
    ("ocamcalib", {"pol": [-200.0, 0.0, 1e300]}, outside("a2", 1e300, TERM2)),
    ("ocamcalib", {"pol": [-200.0] + [0.0] * 99}, re.escape("needs 2..64 values, got 100")),
    ("ocamcalib", {"center_rc": [1e4, 319.5]}, outside(ROW, 1e4, CY)),
    ("ocamcalib", {"center_rc": [239.5, 1e6]}, outside(COL, 1e6, CX)),
    ("ocamcalib", {"center_rc": [1e300, 1e300]}, outside(COL, 1e300, CX)),
    ("ocamcalib", {"center_rc": [math.nan, 319.5]}, not_finite(ROW, math.nan, CY)),
    (
        "ocamcalib",
        {"affine": [1.0, 5.0, 0.0]},
        re.escape("affine d = 5.0 is outside the sane range [-0.5, 0.5]"),
    ),
    ("ocamcalib", {"size_hw": [0, 640]}, re.escape(SIZE_MSG + "height is 0")),
    ("ocamcalib", {"size_hw": [-480, 640]}, re.escape(SIZE_MSG + "height is -480")),
    # a centre far off the image that the range admits, and a lens whose valid radius
    # (where atan2(pol(rho), rho) stops rising, 447 px) does not reach the image
    (
        "ocamcalib",
        {"center_rc": [-400.0, -500.0], "pol": [-200.0, 0.0, -1e-3]},
        no_coverage("ocamcalib"),
    ),
    # equidistant
    ("equidistant", {"f": math.nan}, not_finite("f", math.nan, FOCAL)),
    ("equidistant", {"f": math.inf}, not_finite("f", math.inf, FOCAL)),
    ("equidistant", {"f": 1e300}, outside("f", 1e300, FOCAL)),
    ("equidistant", {"f": 1e-300}, outside("f", 1e-300, FOCAL)),
    ("equidistant", {"f": -150.0}, outside("f", -150.0, FOCAL)),
    ("equidistant", {"center_xy": [1e4, 239.5]}, outside("center_xy[0]", 1e4, CX)),
    ("equidistant", {"center_xy": [319.5, 1e6]}, outside("center_xy[1]", 1e6, CY)),
    ("equidistant", {"center_xy": [1e300, 239.5]}, outside("center_xy[0]", 1e300, CX)),
    ("equidistant", {"center_xy": [math.nan, 239.5]}, not_finite("center_xy[0]", math.nan, CX)),
    ("equidistant", {"center_xy": [-math.inf, 239.5]}, not_finite("center_xy[0]", -math.inf, CX)),
    (
        "equidistant",
        {"center_xy": [1.0, 2.0, 3.0]},
        re.escape("center_xy needs 2..2 values, got 3"),
    ),
    ("equidistant", {"fov_deg": 1e-9}, outside("fov_deg", 1e-9, "[1, 360) (degrees)")),
    ("equidistant", {"fov_deg": 360.0}, outside("fov_deg", 360.0, "[1, 360) (degrees)")),
    ("equidistant", {"fov_deg": -190.0}, outside("fov_deg", -190.0, "[1, 360) (degrees)")),
    ("equidistant", {"fov_deg": math.nan}, not_finite("fov_deg", math.nan, "[1, 360) (degrees)")),
    ("equidistant", {"size_hw": [0, 640]}, re.escape(SIZE_MSG + "height is 0")),
    ("equidistant", {"size_hw": [480, -1]}, re.escape(SIZE_MSG + "width is -1")),
    ("equidistant", {"size_hw": [480.5, 640]}, re.escape(SIZE_MSG + "height is 480.5")),
    (
        "equidistant",
        {"center_xy": [-640.0, -480.0], "f": 100.0, "fov_deg": 90.0},
        no_coverage("equidistant"),
    ),
    *(case for kind in K_KINDS for case in k_cases(kind)),
    # Kannala-Brandt
    ("kannala_brandt", {"k": [1e300, 0.0, 0.0, 0.0]}, outside("k1", 1e300, "[-100, 100]")),
    ("kannala_brandt", {"k": [0.0, 0.0, 0.0, math.nan]}, not_finite("k4", math.nan, "[-100, 100]")),
    (
        "kannala_brandt",
        {"max_incidence_deg": 1e300},
        outside("max_incidence_deg", 1e300, "[1, 180] (degrees)"),
    ),
    (
        "kannala_brandt",
        {"fx": 10.0, "fy": 10.0, "cx": -640.0, "cy": -480.0},
        no_coverage("kannala_brandt"),
    ),
    # unified: xi >= 0 (xi = 0 is a pinhole)
    ("unified", {"xi": -0.5}, outside("xi", -0.5, "[0, 10]")),
    ("unified", {"xi": 11.0}, outside("xi", 11.0, "[0, 10]")),
    ("unified", {"xi": math.nan}, not_finite("xi", math.nan, "[0, 10]")),
    ("unified", {"dist": [0.0, 1e300, 0.0, 0.0]}, outside("k2", 1e300, "[-1000, 1000]")),
    (
        "unified",
        {"fx": 100.0, "fy": 100.0, "cx": -640.0, "cy": -480.0, "xi": 2.0, "dist": [0.0] * 4},
        no_coverage("unified"),
    ),
    # double sphere
    ("double_sphere", {"xi": 1.0}, outside("xi", 1.0, "(-1, 1)")),
    ("double_sphere", {"xi": -1e300}, outside("xi", -1e300, "(-1, 1)")),
    ("double_sphere", {"alpha": 1.0}, outside("alpha", 1.0, "[0, 1)")),
    ("double_sphere", {"alpha": -0.1}, outside("alpha", -0.1, "[0, 1)")),
    ("double_sphere", {"alpha": math.inf}, not_finite("alpha", math.inf, "[0, 1)")),
    (
        "double_sphere",
        {"fx": 100.0, "fy": 100.0, "cx": -640.0, "cy": -480.0, "xi": 0.0, "alpha": 0.9},
        no_coverage("double_sphere"),
    ),
    # extended unified
    ("eucm", {"alpha": 1.0}, outside("alpha", 1.0, "[0, 1)")),
    ("eucm", {"alpha": -1e-300}, outside("alpha", -1e-300, "[0, 1)")),
    ("eucm", {"beta": 0.0}, outside("beta", 0.0, "[1e-06, 1000]")),
    ("eucm", {"beta": -1.0}, outside("beta", -1.0, "[1e-06, 1000]")),
    ("eucm", {"beta": 1e300}, outside("beta", 1e300, "[1e-06, 1000]")),
    (
        "eucm",
        {"fx": 100.0, "fy": 100.0, "cx": -640.0, "cy": -480.0, "alpha": 0.9, "beta": 1.0},
        no_coverage("eucm"),
    ),
    # pinhole with radial-tangential distortion
    (
        "pinhole_radtan",
        {"dist": [1e300, 0.0, 0.0, 0.0, 0.0]},
        outside("k1", 1e300, "[-1000, 1000]"),
    ),
    (
        "pinhole_radtan",
        {"dist": [0.0, 0.0, math.nan, 0.0, 0.0]},
        not_finite("p1", math.nan, "[-1000, 1000]"),
    ),
    (
        "pinhole_radtan",
        {"fx": 100.0, "fy": 100.0, "cx": -640.0, "cy": -480.0, "dist": [-0.5, 0.0, 0.0, 0.0, 0.0]},
        no_coverage("pinhole_radtan"),
    ),
]
CASE_IDS = [f"{kind}-{'-'.join(f'{k}={v}' for k, v in o.items())}"[:90] for kind, o, _ in CASES]


def params_of(kind: str, overrides: dict) -> dict:
    return {**BASE[kind], **overrides}


@pytest.mark.parametrize(("kind", "overrides", "match"), CASES, ids=CASE_IDS)
def test_constructor_refuses_the_parameter(kind: str, overrides: dict, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        CLASSES[kind](**params_of(kind, overrides))


@pytest.mark.parametrize(("kind", "overrides", "match"), CASES, ids=CASE_IDS)
def test_from_params_refuses_the_parameter(kind: str, overrides: dict, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        from_params({"type": kind, **params_of(kind, overrides)})


@pytest.mark.parametrize(("kind", "overrides", "match"), CASES, ids=CASE_IDS)
def test_load_of_a_params_file_refuses_the_parameter(
    tmp_path: Path, kind: str, overrides: dict, match: str
) -> None:
    path = tmp_path / "camera.json"
    path.write_text(json.dumps({"type": kind, **params_of(kind, overrides)}))  # NaN as NaN
    with pytest.raises(CalibrationError, match=match) as info:
        load(path)
    assert str(info.value).startswith(str(path))


def ocam_text(p: dict) -> str:
    def line(values: list[float]) -> str:
        return " ".join(repr(float(v)) for v in values)

    return (
        f"#direct\n\n{len(p['pol'])} {line(p['pol'])}\n\n#inverse\n\n3 200.0 100.0 0.0\n\n"
        f"#center\n\n{line(p['center_rc'])}\n\n#affine\n\n{line(p['affine'])}\n\n"
        f"#size\n\n{p['size_hw'][0]} {p['size_hw'][1]}\n"
    )


# The text format's own parser refuses NaN and inf before the model sees them.
OCAM_FINITE = [i for i, c in enumerate(CASES) if c[0] == "ocamcalib" and "finite" not in c[2]]


@pytest.mark.parametrize(
    ("kind", "overrides", "match"),
    [CASES[i] for i in OCAM_FINITE],
    ids=[CASE_IDS[i] for i in OCAM_FINITE],
)
@pytest.mark.filterwarnings("ignore::spherefast_warp.errors.CalibrationWarning")
def test_load_of_a_calib_results_file_refuses_the_parameter(
    tmp_path: Path, kind: str, overrides: dict, match: str
) -> None:
    path = tmp_path / "calib_results.txt"
    path.write_text(ocam_text(params_of(kind, overrides)))
    with pytest.raises(CalibrationError, match=match) as info:
        load(path)
    assert str(info.value).startswith(str(path))


def opencv_json(fx, fy, cx, cy, dist, model: str, **extra) -> dict:
    k = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    return {"model": model, "K": k, "D": dist, "width": 640, "height": 480, **extra}


def kalibr_yaml(model: str, intrinsics: list[float]) -> str:
    return (
        f"cam0:\n  camera_model: {model}\n  distortion_model: none\n  distortion_coeffs: []\n"
        f"  intrinsics: {intrinsics}\n  resolution: [640, 480]\n"
    )


NATIVE = [
    (
        "fisheye.json",
        opencv_json(190.0, 190.0, 1e6, 240.0, [0.0] * 4, "fisheye"),
        outside("cx", 1e6, CX),
    ),
    (
        "fisheye.json",
        opencv_json(10.0, 10.0, -640.0, -480.0, [0.0] * 4, "fisheye"),
        no_coverage("kannala_brandt"),
    ),
    (
        "pinhole.json",
        opencv_json(400.0, 400.0, 320.0, 1e4, [0.0] * 5, "pinhole"),
        outside("cy", 1e4, CY),
    ),
    (
        "omni.json",
        opencv_json(500.0, 500.0, 320.0, 240.0, [0.0] * 4, "omnidir", xi=-0.5),
        outside("xi", -0.5, "[0, 10]"),
    ),
    (
        "ds.yaml",
        kalibr_yaml("ds", [0.0, 1.5, 120.0, 120.0, 320.0, 240.0]),
        outside("alpha", 1.5, "[0, 1)"),
    ),
    (
        "ds.yaml",
        kalibr_yaml("ds", [0.0, 0.5, 1e-300, 120.0, 320.0, 240.0]),
        outside("fx", 1e-300, FOCAL),
    ),
    (
        "eucm.yaml",
        kalibr_yaml("eucm", [0.6, 1.0, 160.0, 160.0, 1e6, 240.0]),
        outside("cx", 1e6, CX),
    ),
    (
        "eucm.yaml",
        kalibr_yaml("eucm", [0.6, 0.0, 160.0, 160.0, 320.0, 240.0]),
        outside("beta", 0.0, "[1e-06, 1000]"),
    ),
]


@pytest.mark.parametrize(("name", "content", "match"), NATIVE)
def test_load_of_opencv_and_kalibr_files_refuses_the_parameter(
    tmp_path: Path, name: str, content, match: str
) -> None:
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(CalibrationError, match=match) as info:
        load(path)
    assert str(info.value).startswith(str(path))


def test_from_fov_refuses_a_tiny_field_of_view_and_a_margin_wider_than_the_image() -> None:
    with pytest.raises(CalibrationError, match=outside("fov_deg", 1e-9, "[1, 360) (degrees)")):
        EquidistantModel.from_fov(1e-9, size_hw=(480, 640))
    with pytest.raises(CalibrationError, match=outside("fov_deg", 400.0, "[1, 360) (degrees)")):
        EquidistantModel.from_fov(400.0, size_hw=(480, 640))
    with pytest.raises(
        CalibrationError, match=re.escape("margin_px = 240 leaves no image circle in a 640x480")
    ):
        EquidistantModel.from_fov(190.0, size_hw=(480, 640), margin_px=240.0)
    with pytest.raises(CalibrationError, match=re.escape(SIZE_MSG + "height is 0")):
        EquidistantModel.from_fov(190.0, size_hw=(0, 640))


# What the ranges accept -----------------------------------------------------------------


def test_the_extremes_of_every_range_are_accepted() -> None:
    """The bounds are inclusive where they say so, and a centre one image off is fine."""
    h, w = SIZE
    extremes = [
        ("equidistant", {"f": 0.8, "center_xy": [319.5, 239.5], "fov_deg": 359.0}),
        ("equidistant", {"f": 8e5, "fov_deg": 1.0}),
        ("equidistant", {"center_xy": [-w, 2.0 * h], "f": 400.0, "fov_deg": 300.0}),
        ("ocamcalib", {"center_rc": [2.0 * h, -w]}),
        ("ocamcalib", {"center_rc": [h - 40.0, 30.0], "affine": [1.02, 0.02, -0.02]}),
        ("kannala_brandt", {"cx": 2.0 * w, "cy": -h, "fx": 400.0, "fy": 400.0}),
        ("unified", {"xi": 0.0}),
        ("unified", {"xi": 10.0, "fx": 5000.0, "fy": 5000.0, "dist": [0.0] * 4}),
        ("double_sphere", {"xi": 0.999, "alpha": 0.0}),
        ("eucm", {"alpha": 0.0, "beta": 1000.0}),
        ("pinhole_radtan", {"fx": 4.0 * 800.0, "fy": 800.0, "skew": 1600.0}),
    ]
    for kind, overrides in extremes:
        model = CLASSES[kind](**params_of(kind, overrides))
        assert model.valid_mask().any(), (kind, overrides)


def checked_focal(model) -> float:
    """The focal length the model's range bounds (|a0| for OCamCalib)."""
    if isinstance(model, KMatrixModel):
        return min(model.fx, model.fy)
    return model.focal_px


def real_calibrations(shared: Path) -> list[Path]:
    files = [
        *shared.glob("*/calib_results*.txt"),
        *shared.glob("calib-files/*.txt"),
        *shared.glob("*/calibration.json"),
        *shared.glob("*/*/calibration_and_corners.json"),
        *shared.glob("*/*.yaml"),
    ]
    return sorted(files)


@pytest.mark.filterwarnings("ignore::spherefast_warp.errors.CalibrationWarning")
def test_every_real_calibration_loads_well_inside_the_ranges(shared_datasets: Path) -> None:
    files = real_calibrations(shared_datasets) + sorted((REPO / "recordings").glob("*_calib.txt"))
    assert len(files) >= 12
    kinds = set()
    for path in files:
        model = load(path)
        kinds.add(type(model).__name__)
        h, w = model.size_hw
        ratio = checked_focal(model) / math.hypot(h, w)
        assert 0.05 <= ratio <= 1.0, (path, ratio)  # the range is 1e-3 .. 1e3: 50x margin
        cx, cy = model.principal_point_xy
        assert 0.4 * w <= cx <= 0.6 * w and 0.4 * h <= cy <= 0.6 * h, path
        assert model.valid_mask().mean() > 0.9, path
    assert kinds == {"OCamModel", "DoubleSphereModel", "PinholeRadtanModel"}


def test_the_repository_fixture_models_still_build(tmp_path: Path) -> None:
    """The demo cameras and the synthetic lenses other tests build (their parameters)."""
    from loopback import write_demo_cameras

    files = write_demo_cameras(tmp_path)
    assert len(files) == 2
    for path in files.values():
        assert load(path).valid_mask().mean() > 0.5
    eq = EquidistantModel.from_fov(190.0, size_hw=(120, 160), margin_px=-60.0)
    assert eq.valid_mask().all()
    tiny = EquidistantModel.from_fov(90.0, size_hw=(32, 32))
    assert 0 < tiny.valid_mask().sum() < 32 * 32
    small = OCamModel([-30.0, 0.0, 0.012], (23.5, 31.5), (1.0, 0.0, 0.0), (48, 64))
    assert small.valid_mask().all()


# The ring table is bounded by the image, whatever the model's numbers ----------------------


class _Unvalidated(EquidistantModel):
    """A user's own model that skips every parameter check (a centre 1e6 px away)."""

    def __init__(self, f: float, center_xy: tuple[float, float], size_hw, fov_deg: float):
        self.f, self.center_xy, self.size_hw, self.fov_deg = f, center_xy, size_hw, fov_deg


def peak_traced_mb(fn) -> tuple[object, float]:
    tracemalloc.start()
    try:
        out = fn()
        return out, tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


def test_the_radial_table_of_a_far_centre_is_not_built() -> None:
    # f = 1e6 px keeps the pixels 1.4e6 px from the centre valid (81 degrees); the table
    # along that radius would be 5.7e6 entries of 16-point rings, several GiB to build.
    model = _Unvalidated(1e6, (1e6, 1e6), (48, 64), 190.0)
    assert model.valid_mask().all()
    check_xy = np.array([[10.0, 10.0], [30.0, 20.0], [50.0, 40.0]])
    table, peak = peak_traced_mb(
        lambda: build_radial(model, RING_MODES["constant"], 3.0, 0.0, check_xy)
    )
    assert table is None  # the caller evaluates the ring per pixel instead
    assert peak < 8.0


@pytest.mark.parametrize("corner", [(-1.0, -1.0), (2.0, -1.0), (-1.0, 2.0), (2.0, 2.0)])
def test_every_accepted_centre_gets_a_radial_table_of_at_most_two_diagonals(corner) -> None:
    h, w = SIZE
    # the most anisotropic K the range accepts (fx / fy = 5) stretches the symmetric plane
    model = PinholeRadtanModel(2000.0, 400.0, corner[0] * w, corner[1] * h, [0.0] * 5, SIZE)
    centre, b = radial_frame(model)
    n = table_length(model.size_hw, centre, np.linalg.inv(b), RADIAL_STEP_PX)
    diagonal_uv = math.hypot(w, h * 2000.0 / 400.0)
    assert n is not None
    assert n * RADIAL_STEP_PX <= 2.0 * diagonal_uv + 6 * RADIAL_STEP_PX
    # ... and a centre one more image size out, beyond the accepted box, gets none
    far = (2.0 * np.array(corner) - 0.5) * np.array([w, h])
    assert table_length(model.size_hw, far, np.linalg.inv(b), RADIAL_STEP_PX) is None


def test_detector_on_an_unvalidated_far_centre_builds_in_bounded_memory() -> None:
    SphereFast(EquidistantModel.from_fov(190.0, (48, 64)), device="cpu")  # compile outside
    model = _Unvalidated(1e6, (1e6, 1e6), (48, 64), 190.0)
    det, peak = peak_traced_mb(lambda: SphereFast(model, device="cpu", threads=1))
    assert peak < 64.0
    assert all(stage.lut.radial is None and stage.lut.mask.any() for stage in det._stages)
    image = np.zeros((48, 64), np.uint8)
    image[16:32, 20:44] = 200
    assert len(det.detect(image)) > 0


def test_detector_on_the_farthest_accepted_centre_builds_in_bounded_memory() -> None:
    SphereFast(EquidistantModel.from_fov(190.0, (48, 64)), device="cpu")  # compile outside
    model = EquidistantModel(80.0, (-64.0, 96.0), (48, 64), 300.0)  # (-w, 2h): a corner
    det, peak = peak_traced_mb(lambda: SphereFast(model, device="cpu", threads=1))
    assert peak < 64.0
    assert all(stage.lut.mask.any() for stage in det._stages)


def test_detector_on_an_absurd_calibration_is_a_typed_error_not_a_memory_error(
    tmp_path: Path,
) -> None:
    """What detect, process and serve do: load the file, then build the detector."""
    for kind, overrides in [
        ("ocamcalib", {"center_rc": [1e6, 1e6]}),
        ("equidistant", {"center_xy": [1e6, 1e6], "f": 1e6}),
        ("equidistant", {"center_xy": [1e4, 1e4]}),
    ]:
        path = tmp_path / f"{kind}.json"
        path.write_text(json.dumps({"type": kind, **params_of(kind, overrides)}))
        with pytest.raises(SphereFastError, match="is outside the sane range"):
            SphereFast(load(path), device="cpu")


def test_opencv_file_storage_calibration_with_a_far_centre(tmp_path: Path) -> None:
    path = tmp_path / "fisheye.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("K", np.array([[190.0, 0.0, 1e6], [0.0, 190.0, 240.0], [0.0, 0.0, 1.0]]))
    fs.write("D", np.zeros((1, 4)))
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.release()
    with pytest.raises(CalibrationError, match=outside("cx", 1e6, CX)):
        load(path)
