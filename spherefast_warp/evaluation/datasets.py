"""The evaluation's lenses and real data: ideal fisheyes, real calibrations, checkerboards.

Real data lives outside the project, in ``../shared/datasets`` relative to the repository
root (each folder's ``SOURCE.md`` says where it came from); nothing is copied into the
repository, and every loader returns nothing (or raises :class:`FileNotFoundError` when
asked for one set by name) when the folder is absent.

The toolbox checkerboard sets (``ocamcalib-toolbox-samples/{Fisheye2,KaidanOmni}``) give
per image the OCamCalib toolbox's sub-pixel corners (calibration ``CalibData_ALL2``) as
ground truth. The toolbox's MATLAB values are 1-based; everything here is 0-based
(x = column, y = row).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..camera import CameraModel, EquidistantModel, OCamModel, load
from ..camera.loaders import TOOLBOX_CALIBRATION
from ..errors import ParameterError

#: The toolbox sets and their lens class.
TOOLBOX_SETS: dict[str, str] = {"Fisheye2": "fisheye", "KaidanOmni": "catadioptric"}
_CALIBRATION = TOOLBOX_CALIBRATION


def shared_datasets_dir() -> Path | None:
    """The real third-party data sets: ``$SPHEREFAST_DATASETS`` if set, else
    ``<repo>/../shared/datasets``; None if the folder does not exist."""
    env = os.environ.get("SPHEREFAST_DATASETS")
    path = Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "datasets"
    return path if path.is_dir() else None


def lenses(size: int = 640, *, include_real: bool = False) -> dict[str, CameraModel]:
    """The suite's lenses: ideal equidistant fisheyes of 90, 150 and 190 degrees.

    Args:
        size: square image side, pixels (the image circle is inscribed, 8 px margin).
        include_real: also add every real calibration of :func:`real_calibrations`.

    Returns:
        ``{name: model}``, e.g. ``"equidistant-190"``.

    Example:
        >>> sorted(lenses(320))
        ['equidistant-150', 'equidistant-190', 'equidistant-90']
    """
    if size < 32:
        raise ParameterError(f"size must be >= 32 pixels, got {size}")
    out: dict[str, CameraModel] = {
        f"equidistant-{fov}": EquidistantModel.from_fov(float(fov), size_hw=(size, size))
        for fov in (90, 150, 190)
    }
    if include_real:
        out.update(real_calibrations())
    return out


def real_calibrations(root: Path | None = None) -> dict[str, CameraModel]:
    """Every real calibration in the shared data sets (empty when they are absent).

    Every file loads with :func:`spherefast_warp.camera.load`: ``calib_results*.txt``
    (named after their folder, or their stem in ``calib-files``) and the toolbox sets
    (named ``toolbox-Fisheye2`` and ``toolbox-KaidanOmni``).
    A file whose inverse polynomial is poor loads with a ``CalibrationWarning``.
    """
    root = shared_datasets_dir() if root is None else Path(root)
    if root is None:
        return {}
    out: dict[str, CameraModel] = {}
    for path in sorted(root.glob("*/calib_results*.txt")):
        out[path.parent.name] = load(path)
    for path in sorted(root.glob("calib-files/*.txt")):
        out[path.stem] = load(path)
    for name in TOOLBOX_SETS:
        if (root / "ocamcalib-toolbox-samples" / name).is_dir():
            out[f"toolbox-{name}"] = load_toolbox_set(name, root).model
    return out


@dataclass(frozen=True, eq=False)
class CheckerboardImage:
    """One checkerboard image with the toolbox's corners (0-based, x = column, y = row).

    Attributes:
        name: image file name.
        image: ``[H, W]`` uint8 grey image.
        corners_xy: ``[N, 2]`` float64 corners, pixels.
        corners_board: ``[N, 2]`` the corners' board-plane coordinates (board units).
        board_pose: ``[3, 3]`` RRfin (columns r1, r2, t): a board point (X, Y) is at
            ``RRfin @ [X, Y, 1]`` in the toolbox camera frame.
        model: the set's camera model.
        lens_class: ``"fisheye"`` or ``"catadioptric"``.
        square: board square size (board units).
    """

    name: str
    image: np.ndarray
    corners_xy: np.ndarray
    corners_board: np.ndarray
    board_pose: np.ndarray
    model: OCamModel
    lens_class: str
    square: float


@dataclass(frozen=True, eq=False)
class ToolboxSet:
    """A toolbox checkerboard set: its model and per-image metadata (images load lazily)."""

    name: str
    folder: Path
    model: OCamModel
    lens_class: str
    square: float
    entries: tuple[dict, ...]
    corners_board: np.ndarray

    def __len__(self) -> int:
        return len(self.entries)

    def __iter__(self) -> Iterator[CheckerboardImage]:
        for entry in self.entries:
            path = self.folder / entry["file"]
            image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise FileNotFoundError(f"cannot read image {path}")
            corners = np.stack(
                [
                    np.asarray(entry["corners_col_1based"], float) - 1.0,
                    np.asarray(entry["corners_row_1based"], float) - 1.0,
                ],
                axis=1,
            )
            yield CheckerboardImage(
                name=Path(entry["file"]).name,
                image=image,
                corners_xy=corners,
                corners_board=self.corners_board,
                board_pose=np.asarray(entry["RRfin_r1_r2_t"], dtype=np.float64),
                model=self.model,
                lens_class=self.lens_class,
                square=self.square,
            )


def load_toolbox_set(name: str, root: Path | None = None) -> ToolboxSet:
    """Load ``ocamcalib-toolbox-samples/<name>`` (``"Fisheye2"`` or ``"KaidanOmni"``).

    Uses calibration ``CalibData_ALL2`` (sub-pixel corners): the model is read by
    :func:`spherefast_warp.camera.load` (:meth:`OCamModel.from_matlab`: the 1-based centre
    made 0-based) and corners become 0-based on iteration.

    Raises:
        ParameterError: an unknown set name.
        FileNotFoundError: the shared data sets are absent.

    Example:
        >>> s = load_toolbox_set("Fisheye2")  # doctest: +SKIP
        >>> first = next(iter(s)); first.image.shape, first.corners_xy.shape  # doctest: +SKIP
        ((480, 748), (48, 2))
    """
    if name not in TOOLBOX_SETS:
        raise ParameterError(f"unknown toolbox set {name!r}; expected one of {list(TOOLBOX_SETS)}")
    root = shared_datasets_dir() if root is None else Path(root)
    folder = None if root is None else root / "ocamcalib-toolbox-samples" / name
    if folder is None or not (folder / "calibration_and_corners.json").is_file():
        raise FileNotFoundError(f"toolbox set {name} not found (looked in {folder})")
    path = folder / "calibration_and_corners.json"
    model = load(path, camera=_CALIBRATION)
    assert isinstance(model, OCamModel)  # what the loader makes of a toolbox file
    data = json.loads(path.read_text())
    calib = next(v for k, v in data["calibrations"].items() if k.startswith(_CALIBRATION))
    board = np.stack(
        [np.asarray(calib["board_points_Xt"], float), np.asarray(calib["board_points_Yt"], float)],
        axis=1,
    )
    return ToolboxSet(
        name=name,
        folder=folder,
        model=model,
        lens_class=TOOLBOX_SETS[name],
        square=float(calib["board"]["square_size_dX"]),
        entries=tuple(calib["images"]),
        corners_board=board,
    )


def board_to_bearings(points_board: np.ndarray, board_pose: np.ndarray) -> np.ndarray:
    """OpenCV-frame unit bearings of board points ``[N, 2]`` under RRfin ``[3, 3]``.

    The toolbox frame has the scene at -z; OpenCV's is ``(y, x, -z)`` of it.
    """
    pts = np.asarray(points_board, dtype=np.float64).reshape(-1, 2)
    cam = np.c_[pts, np.ones(len(pts))] @ np.asarray(board_pose, dtype=np.float64).T
    cv = np.stack([cam[:, 1], cam[:, 0], -cam[:, 2]], axis=1)
    return cv / np.linalg.norm(cv, axis=1, keepdims=True)


def board_region_mask(sample: CheckerboardImage, margin_squares: float = 0.5) -> np.ndarray:
    """``[H, W]`` bool: the image of the corner grid's bounding rectangle, grown by
    ``margin_squares`` squares on the board plane (the precision region of real data).

    Half a square covers every corner's neighbourhood without reaching the board's outer
    border, whose junctions are real corners that have no ground truth.
    """
    lo = sample.corners_board.min(axis=0) - margin_squares * sample.square
    hi = sample.corners_board.max(axis=0) + margin_squares * sample.square
    t = np.linspace(0.0, 1.0, 200, endpoint=False)[:, None]
    sides = [
        lo + t * ([hi[0], lo[1]] - lo),
        [hi[0], lo[1]] + t * ([0, hi[1] - lo[1]]),
        hi + t * ([lo[0], hi[1]] - hi),
        [lo[0], hi[1]] + t * ([0, lo[1] - hi[1]]),
    ]
    outline = np.concatenate(sides, axis=0)
    xy, _ = sample.model.project(board_to_bearings(outline, sample.board_pose))
    mask = np.zeros(sample.image.shape[:2], dtype=np.uint8)
    cv2.fillPoly(mask, [np.round(xy * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


#: Real image sets of each lens: (folder, calibration file or "toolbox", image glob, lens
#: class). The toolbox sets also carry corners (:func:`load_toolbox_set`); the others
#: are scenes without ground truth, scored for their rim only.
REAL_IMAGE_SETS: dict[str, tuple[str, str, str, str]] = {
    "Fisheye2": ("ocamcalib-toolbox-samples/Fisheye2", "toolbox", "images/*.jpg", "fisheye"),
    "KaidanOmni": (
        "ocamcalib-toolbox-samples/KaidanOmni",
        "toolbox",
        "images/*.jpg",
        "catadioptric",
    ),
    "kodak-pixpro-sp360": (
        "kodak-pixpro-sp360",
        "calib_results_kodak.txt",
        "images/*.jpg",
        "fisheye>180",
    ),
    "vivekmudgal-fisheye-webcam": (
        "vivekmudgal-fisheye-webcam",
        "calib_results.txt",
        "calib_images/*.jpg",
        "fisheye",
    ),
    "jingdongzhang-fisheye-752x480": (
        "jingdongzhang-fisheye-752x480",
        "calib_results.txt",
        "images/*.jpg",
        "fisheye",
    ),
    "matsuren-dscamera-doublesphere": (
        "matsuren-dscamera-doublesphere",
        "calibration.json",
        "sample.jpg",
        "fisheye",
    ),
}


def real_image_set(name: str, root: Path | None = None) -> tuple[CameraModel, list[Path]]:
    """The camera model and the image files of :data:`REAL_IMAGE_SETS` ``name``.

    Raises:
        ParameterError: an unknown set.
        FileNotFoundError: the set is absent.
    """
    if name not in REAL_IMAGE_SETS:
        raise ParameterError(f"unknown image set {name!r}; expected one of {list(REAL_IMAGE_SETS)}")
    folder_name, calib, pattern, _ = REAL_IMAGE_SETS[name]
    root = shared_datasets_dir() if root is None else Path(root)
    folder = None if root is None else root / folder_name
    if folder is None or not folder.is_dir():
        raise FileNotFoundError(f"image set {name} not found (looked in {folder})")
    import warnings

    from ..errors import CalibrationWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        model = load_toolbox_set(name, root).model if calib == "toolbox" else load(folder / calib)
    return model, sorted(folder.glob(pattern))


def read_gray(path: Path) -> np.ndarray:
    """An image file as ``[H, W]`` uint8 grey.

    Raises:
        FileNotFoundError: the file cannot be read.
    """
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return image
