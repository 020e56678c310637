"""Calibration files -> camera models: one :func:`load` for every format users have.

Formats (detected by extension and content, see :data:`KNOWN_FORMATS`):

* OpenCV ``cv::FileStorage`` YAML / XML / JSON, or a plain YAML / JSON mapping, with
  ``K`` (or ``camera_matrix``), ``D`` (or ``distortion_coefficients``), optional ``xi``
  and the image size: ``xi`` means cv2.omnidir (unified + radtan), 4 coefficients
  cv2.fisheye (Kannala-Brandt), 5 a pinhole (plumb_bob). A ``model`` key
  (``fisheye``, ``omnidir``, ``pinhole``) overrides the guess.
* ROS ``camera_info`` YAML (``distortion_model`` plumb_bob or equidistant).
* Kalibr camchain YAML (``cam0``...: pinhole-radtan, pinhole-equidistant, pinhole-none,
  omni-none, omni-radtan, ds-none, eucm-none).
* Basalt calibration JSON (``value0.intrinsics``: ds, kb4, eucm, ucm, pinhole).
* OCamCalib ``calib_results.txt``, and the toolbox's MATLAB calibration exported as JSON
  (``calibration_and_corners.json`` of the OCamCalib sample sets: ``calibrations`` ->
  ``ocam_model_matlab`` with ``ss``, 1-based ``xc`` / ``yc``, ``c d e``, the size).
* spherefast's own JSON: a model's :meth:`~CameraModel.params` (``type``, ``size_hw``...),
  as the MCAP metadata and the service store it.

YAML other than OpenCV's own needs ``ruamel.yaml``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import CalibrationError
from .base import CameraModel
from .double_sphere import DoubleSphereModel
from .equidistant import EquidistantModel
from .eucm import EUCMModel
from .kannala_brandt import KannalaBrandtModel
from .ocam import OCamModel
from .pinhole_radtan import PinholeRadtanModel
from .unified import UnifiedModel

#: What :func:`load` reads, as named in its error messages.
KNOWN_FORMATS = (
    "OpenCV YAML/XML/JSON with K, D [, xi] and the image size (cv2.fisheye, cv2.omnidir, "
    "pinhole plumb_bob)",
    "ROS camera_info YAML (plumb_bob, equidistant)",
    "Kalibr camchain YAML (pinhole-radtan, pinhole-equidistant, pinhole-none, omni-none, "
    "omni-radtan, ds-none, eucm-none)",
    "Basalt calibration JSON (ds, kb4, eucm, ucm, pinhole)",
    "OCamCalib calib_results.txt",
    "OCamCalib toolbox JSON (calibrations -> ocam_model_matlab)",
    "spherefast params() JSON (type, size_hw, ...)",
)
_MAX_BYTES = 4 << 20
#: The calibration of a toolbox JSON file read by default: the one with the toolbox's
#: sub-pixel corners (the README's results and the evaluation use it).
TOOLBOX_CALIBRATION = "CalibData_ALL2"
_ALIASES = {
    "K": ("K", "camera_matrix", "cameraMatrix", "intrinsic_matrix", "mtx"),
    "D": ("D", "distortion_coefficients", "dist_coeffs", "distCoeffs", "dist", "distortion"),
    "model": ("model", "camera_model", "distortion_model", "type"),
}
_MODEL_NAMES = {
    "fisheye": "kb",
    "equidistant": "kb",
    "kannala_brandt": "kb",
    "kb4": "kb",
    "omnidir": "unified",
    "omni": "unified",
    "unified": "unified",
    "mei": "unified",
    "pinhole": "pinhole",
    "plumb_bob": "pinhole",
    "radtan": "pinhole",
    "pinhole_radtan": "pinhole",
}


def load(path: str | os.PathLike[str], *, camera: int | str = 0) -> CameraModel:
    """Read a calibration file of any supported format (see :data:`KNOWN_FORMATS`).

    Args:
        path: the calibration file.
        camera: which camera of a multi-camera file (Kalibr camchain, Basalt): an index,
            or a Kalibr key such as ``"cam1"``; in an OCamCalib toolbox JSON, the start of
            a calibration's name (default: :data:`TOOLBOX_CALIBRATION`).

    Returns:
        The camera model the file describes.

    Raises:
        CalibrationError: unreadable file, unknown format (the message lists the known
            ones), missing or malformed fields, or absurd parameters; the message names
            the file.

    Example:
        >>> cam = load("calibration.json")  # doctest: +SKIP
        >>> type(cam).__name__, cam.size_hw  # doctest: +SKIP
        ('DoubleSphereModel', (480, 640))
    """
    path = Path(path)
    try:
        raw = path.read_bytes()[: _MAX_BYTES + 1]
    except OSError as exc:
        raise CalibrationError(f"cannot read calibration file {path}: {exc}") from exc
    if len(raw) > _MAX_BYTES:
        raise CalibrationError(f"{path}: larger than {_MAX_BYTES >> 20} MiB: not a calibration")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CalibrationError(f"{path}: not a text file ({exc})") from exc
    head, ext = text.lstrip(), path.suffix.lower()
    if ext == ".txt" or (ext not in (".json", ".yaml", ".yml", ".xml") and _looks_numeric(head)):
        return OCamModel.from_text(text, source=str(path))
    try:
        data = _parse(path, text, head, ext)
        return _from_mapping(data, camera)
    except CalibrationError as exc:
        if str(exc).startswith(str(path)):
            raise
        raise CalibrationError(f"{path}: {exc}") from exc


def from_params(params: dict[str, Any]) -> CameraModel:
    """Rebuild a model from its :meth:`CameraModel.params` dict (e.g. MCAP metadata).

    Raises:
        CalibrationError: unknown ``type`` or missing fields.
    """
    p = dict(params)
    kind = p.pop("type", None)
    known = (
        "ocamcalib",
        "equidistant",
        "kannala_brandt",
        "unified",
        "double_sphere",
        "eucm",
        "pinhole_radtan",
    )
    if kind not in known:
        raise CalibrationError(f"unknown camera model type {kind!r}; known: {list(known)}")
    try:
        size = tuple(p.pop("size_hw", ()))
        if kind == "ocamcalib":
            return OCamModel(
                p["pol"], tuple(p["center_rc"]), tuple(p["affine"]), size, invpol=p.get("invpol")
            )
        if kind == "equidistant":
            return EquidistantModel(p["f"], tuple(p["center_xy"]), size, p["fov_deg"])
        k = (p.pop("fx"), p.pop("fy"), p.pop("cx"), p.pop("cy"))
        skew = p.pop("skew", 0.0)
        if kind == "kannala_brandt":
            return KannalaBrandtModel(*k, p["k"], size, skew, p.get("max_incidence_deg"))
        if kind == "unified":
            return UnifiedModel(*k, p["xi"], size, p.get("dist", (0.0,) * 4), skew)
        if kind == "double_sphere":
            return DoubleSphereModel(*k, p["xi"], p["alpha"], size, skew)
        if kind == "eucm":
            return EUCMModel(*k, p["alpha"], p["beta"], size, skew)
        return PinholeRadtanModel(*k, p["dist"], size, skew)
    except KeyError as exc:
        raise CalibrationError(f"model parameters of type {kind!r} lack {exc}") from exc
    except (TypeError, ValueError, IndexError) as exc:  # e.g. "center_xy": "" or [1]
        if isinstance(exc, CalibrationError):
            raise
        raise CalibrationError(f"malformed {kind!r} model parameters: {exc}") from exc


# Reading ---------------------------------------------------------------------------------


def _looks_numeric(head: str) -> bool:
    lines = [ln for ln in head.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    return bool(lines) and all(c in "0123456789+-.eE \t" for c in lines[0])


def _unknown(path: Path, why: str) -> CalibrationError:
    known = "; ".join(KNOWN_FORMATS)
    return CalibrationError(f"{path}: not a calibration format I know ({why}). Known: {known}")


def _parse(path: Path, text: str, head: str, ext: str) -> Any:
    if head.startswith(("%YAML:", "<?xml", "<opencv_storage")) or "!!opencv-matrix" in text:
        return _read_filestorage(path, text)
    if ext == ".json" or head.startswith("{"):
        try:
            return _matrices(json.loads(text))
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{path}: invalid JSON: {exc}") from exc
    if ext == ".xml":
        raise _unknown(path, "an XML file that is not OpenCV FileStorage")
    try:
        from ruamel.yaml import YAML
        from ruamel.yaml.error import YAMLError
    except ImportError as exc:  # pragma: no cover - ruamel.yaml is a dependency
        raise CalibrationError(f"{path}: reading YAML needs ruamel.yaml") from exc
    try:
        data = YAML(typ="safe", pure=True).load(text)
    except YAMLError as exc:
        raise _unknown(path, f"neither OpenCV nor plain YAML: {str(exc)[:200]}") from exc
    if not isinstance(data, dict):
        raise _unknown(path, f"the top level is a {type(data).__name__}, not a mapping")
    return _matrices(data)


def _read_filestorage(path: Path, text: str) -> dict[str, Any]:
    flags = cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY
    try:
        fs = cv2.FileStorage(text, flags)
    except (cv2.error, SystemError) as exc:
        raise CalibrationError(f"{path}: OpenCV cannot parse it: {str(exc)[-200:]}") from exc
    try:
        root = fs.root()
        return {key: _node(fs.getNode(key)) for key in root.keys()}
    finally:
        fs.release()


def _node(node: cv2.FileNode) -> Any:
    if node.isMap():
        keys = node.keys()
        if {"rows", "cols", "dt", "data"} <= set(keys):
            return np.asarray(node.mat(), dtype=np.float64)
        return {k: _node(node.getNode(k)) for k in keys}
    if node.isSeq():
        return [_node(node.at(i)) for i in range(node.size())]
    if node.isString():
        return node.string()
    if node.isInt() or node.isReal():
        return node.real()
    return None


def _matrices(obj: Any) -> Any:
    """Turn ``{rows, cols, data}`` mappings (OpenCV JSON, ROS) into arrays, recursively."""
    if isinstance(obj, dict):
        if {"rows", "cols", "data"} <= set(obj):
            try:
                return np.asarray(obj["data"], dtype=np.float64).reshape(
                    int(obj["rows"]), int(obj["cols"])
                )
            except (TypeError, ValueError) as exc:
                raise CalibrationError(f"malformed matrix {obj!r:.80}: {exc}") from exc
        return {k: _matrices(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_matrices(v) for v in obj]
    return obj


# Dispatch --------------------------------------------------------------------------------


def _from_mapping(data: Any, camera: int | str) -> CameraModel:
    if not isinstance(data, dict):
        raise CalibrationError(f"the top level is a {type(data).__name__}, not a mapping")
    if "type" in data and "size_hw" in data:
        return from_params(data)
    if isinstance(data.get("calibrations"), dict):
        return _toolbox(data["calibrations"], camera)
    if isinstance(data.get("value0"), dict) and "intrinsics" in data["value0"]:
        return _basalt(data["value0"], camera)
    if any(isinstance(v, dict) and "camera_model" in v for v in data.values()):
        return _kalibr(data, camera)
    if "camera_model" in data and "intrinsics" in data:
        return _kalibr({"cam0": data}, camera)
    if _get(data, "K") is not None:
        return _opencv(data)
    raise CalibrationError(
        "not a calibration format I know (no K / camera_matrix, no Kalibr cam0, no Basalt "
        f"value0; top-level keys {sorted(data)[:10]}). Known: {'; '.join(KNOWN_FORMATS)}"
    )


def _get(data: dict[str, Any], what: str) -> Any:
    for key in _ALIASES[what]:
        if key in data:
            return data[key]
    return None


def _floats(value: Any, name: str, sizes: tuple[int, ...] | None = None) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{name} must be numbers, got {value!r:.80}") from exc
    if sizes is not None and arr.size not in sizes:
        want = " or ".join(str(s) for s in sizes)
        raise CalibrationError(f"{name} must have {want} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{name} has non-finite values: {arr.tolist()}")
    return arr


def _size_wh(data: dict[str, Any]) -> tuple[int, int]:
    for wk, hk in (("image_width", "image_height"), ("width", "height")):
        if wk in data and hk in data:
            return _integers([data[wk], data[hk]], f"{wk}/{hk}")
    for key in ("image_size", "imageSize", "size", "resolution"):
        if key in data:
            return _integers(data[key], key)
    raise CalibrationError("no image size (image_width/image_height or image_size [w, h])")


def _integers(value: Any, name: str) -> tuple[int, int]:
    w, h = _floats(value, name, (2,))
    if w != int(w) or h != int(h):
        raise CalibrationError(f"{name} must be integers, got {w} x {h}")
    return int(w), int(h)


def _opencv(data: dict[str, Any]) -> CameraModel:
    k = _floats(_get(data, "K"), "K", (9,)).reshape(3, 3)
    if k[1, 0] != 0 or k[2, 0] != 0 or k[2, 1] != 0 or k[2, 2] != 1:
        raise CalibrationError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {k}")
    d_raw = _get(data, "D")
    d = np.zeros(0) if d_raw is None else _floats(d_raw, "D")
    w, h = _size_wh(data)
    fx, fy, cx, cy, skew = k[0, 0], k[1, 1], k[0, 2], k[1, 2], k[0, 1]
    hint = _get(data, "model")
    if "xi" in data:
        kind = "unified"
    elif isinstance(hint, str) and hint.lower() in _MODEL_NAMES:
        kind = _MODEL_NAMES[hint.lower()]
    elif hint is not None:
        raise CalibrationError(f"unknown model {hint!r}; known: {sorted(_MODEL_NAMES)}")
    else:
        kind = "kb" if d.size == 4 else "pinhole"
    if d.size > 5 and not np.any(d[5:]):
        d = d[:5]  # rational / thin-prism terms all zero: a plain plumb_bob
    if kind == "kb":
        return KannalaBrandtModel(fx, fy, cx, cy, _pad(d, 4, "D"), (h, w), skew)
    if kind == "unified":
        xi = _floats(data["xi"], "xi", (1,))[0]
        return UnifiedModel(fx, fy, cx, cy, xi, (h, w), _pad(d, 4, "D"), skew)
    if d.size > 5:
        raise CalibrationError(
            f"D has {d.size} terms: rational / thin-prism / tilt distortion is not supported"
        )
    return PinholeRadtanModel(fx, fy, cx, cy, _pad(d, 5, "D"), (h, w), skew)


def _pad(d: np.ndarray, n: int, name: str) -> np.ndarray:
    if d.size > n:
        raise CalibrationError(f"{name} has {d.size} coefficients; this model takes {n}")
    return np.concatenate([d, np.zeros(n - d.size)])


def _kalibr(data: dict[str, Any], camera: int | str) -> CameraModel:
    key = camera if isinstance(camera, str) else f"cam{camera}"
    cams = sorted(k for k, v in data.items() if isinstance(v, dict) and "camera_model" in v)
    if key not in data or not isinstance(data[key], dict):
        raise CalibrationError(f"Kalibr camchain has no camera {key!r} (it has {cams})")
    cam = data[key]
    try:
        model = str(cam["camera_model"])
        dist_model = str(cam.get("distortion_model", "none"))
        intr = _floats(cam["intrinsics"], f"{key}.intrinsics")
        w, h = _integers(cam["resolution"], f"{key}.resolution")
    except KeyError as exc:
        raise CalibrationError(f"Kalibr camera {key!r} lacks {exc}") from exc
    dist = _floats(cam.get("distortion_coeffs") or [], f"{key}.distortion_coeffs")
    combo = f"{model}-{dist_model}"
    need = {"pinhole": 4, "omni": 5, "ds": 6, "eucm": 6}.get(model)
    if need is not None and intr.size != need:
        raise CalibrationError(f"{key}: {model} needs {need} intrinsics, got {intr.size}")
    size = (h, w)
    if combo == "pinhole-radtan":
        return PinholeRadtanModel(*_k4(intr), _pad(dist, 5, "radtan"), size)
    if combo == "pinhole-none":
        return PinholeRadtanModel(*_k4(intr), np.zeros(5), size)
    if combo == "pinhole-equidistant":
        return KannalaBrandtModel(*_k4(intr), _floats(dist, "equidistant", (4,)), size)
    if combo in ("omni-none", "omni-radtan"):
        return UnifiedModel(*_k4(intr[1:]), intr[0], size, _pad(dist, 4, "radtan"))
    if combo == "ds-none":
        xi, alpha = intr[:2]
        return DoubleSphereModel(*_k4(intr[2:]), xi, alpha, size)
    if combo == "eucm-none":
        alpha, beta = intr[:2]
        return EUCMModel(*_k4(intr[2:]), alpha, beta, size)
    raise CalibrationError(f"Kalibr model {combo!r} of {key} is not supported; {KNOWN_FORMATS[2]}")


def _toolbox(calibrations: dict[str, Any], camera: int | str) -> CameraModel:
    """An OCamCalib toolbox JSON export: one camera, possibly several calibrations of it."""
    prefix = camera if isinstance(camera, str) else TOOLBOX_CALIBRATION
    if isinstance(camera, int) and camera != 0:
        raise CalibrationError(f"a toolbox JSON holds one camera; camera {camera} asked")
    names = sorted(calibrations)
    found = [n for n in names if n.startswith(prefix)]
    if not found and len(names) == 1 and isinstance(camera, int):
        found = names
    if len(found) != 1:
        raise CalibrationError(
            f"{len(found)} calibrations named {prefix!r}...; the file has {names}"
        )
    entry = calibrations[found[0]]
    m = entry.get("ocam_model_matlab") if isinstance(entry, dict) else None
    if not isinstance(m, dict):
        raise CalibrationError(f"calibration {found[0]!r} has no ocam_model_matlab")
    try:
        w, h = _integers([m["width"], m["height"]], "width/height")
        ss = _floats(m["ss"], "ss")
        xc, yc, c, d, e = _floats([m[k] for k in ("xc", "yc", "c", "d", "e")], "xc/yc/c/d/e")
    except KeyError as exc:
        raise CalibrationError(f"ocam_model_matlab of {found[0]!r} lacks {exc}") from exc
    return OCamModel.from_matlab(ss, xc, yc, c, d, e, w, h)


def _basalt(value0: dict[str, Any], camera: int | str) -> CameraModel:
    cams, res = value0.get("intrinsics") or [], value0.get("resolution") or []
    if not isinstance(camera, int) or not 0 <= camera < len(cams):
        raise CalibrationError(f"Basalt file has {len(cams)} cameras; camera {camera!r} asked")
    if len(res) != len(cams):
        raise CalibrationError(f"Basalt file has {len(cams)} cameras but {len(res)} resolutions")
    entry = cams[camera]
    kind, p = entry.get("camera_type"), entry.get("intrinsics") or {}
    w, h = _integers(res[camera], f"resolution[{camera}]")
    size = (h, w)

    def get(*names: str) -> list[float]:
        missing = [n for n in names if n not in p]
        if missing:
            raise CalibrationError(f"Basalt {kind} camera {camera} lacks {missing}")
        return list(_floats([p[n] for n in names], f"Basalt {kind} intrinsics"))

    k = get("fx", "fy", "cx", "cy")
    if kind == "ds":
        return DoubleSphereModel(*_k4(k), *_k2(get("xi", "alpha")), size)
    if kind == "kb4":
        return KannalaBrandtModel(*_k4(k), get("k1", "k2", "k3", "k4"), size)
    if kind == "eucm":
        return EUCMModel(*_k4(k), *_k2(get("alpha", "beta")), size)
    if kind == "ucm":
        return UnifiedModel.from_ucm(*_k4(k), get("alpha")[0], size)
    if kind == "pinhole":
        return PinholeRadtanModel(*_k4(k), np.zeros(5), size)
    raise CalibrationError(f"Basalt camera_type {kind!r} is not supported; {KNOWN_FORMATS[3]}")


def _k4(values: Any) -> tuple[float, float, float, float]:
    """The first four numbers (fx, fy, cx, cy) of an intrinsics vector."""
    v = [float(x) for x in values]
    return v[0], v[1], v[2], v[3]


def _k2(values: Any) -> tuple[float, float]:
    v = [float(x) for x in values]
    return v[0], v[1]
