"""The ``spherefast`` command line: detect, demo, eval, bench."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from .camera import CameraModel, EquidistantModel
from .detector import DEFAULT_RING, SphereFast
from .errors import SphereFastError
from .images import to_gray_u8
from .masks import image_circle_mask, load_mask
from .overlay import draw_keypoints, side_by_side
from .rings import RING_MODES

Command = Callable[[argparse.Namespace], int]
COMMANDS: dict[str, tuple[Callable[[argparse._SubParsersAction], None], Command]] = {}


def load_model(path: str) -> CameraModel:
    """Any supported calibration file (see :func:`spherefast_warp.camera.load`)."""
    from .camera import load

    return load(path)


def add_detector_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threshold", type=int, default=20, help="FAST threshold t (1..254)")
    p.add_argument("--n", type=int, default=9, help="contiguous arc length (9..16)")
    p.add_argument("--ring", default=DEFAULT_RING, choices=["auto", *sorted(RING_MODES)])
    p.add_argument("--rc", type=float, default=None, help="ring radius at the axis, px")
    p.add_argument("--k", type=float, default=None, help="ring growth (linear/lens)")
    p.add_argument("--apex-shift", type=float, default=None, help="apex shift (0 = off)")
    p.add_argument("--merge", type=float, default=None, help="merge radius in rings (0 = off)")
    p.add_argument("--device", default=None, help="cpu, cuda:0, ... (default: CUDA if present)")


def detector_from_args(model: CameraModel, a: argparse.Namespace, **over) -> SphereFast:
    opts = dict(threshold=a.threshold, n=a.n, ring=a.ring, rc=a.rc, k=a.k,
                apex_shift=a.apex_shift, merge=a.merge, device=a.device)  # fmt: skip
    opts.update(over)
    return SphereFast(model, **opts)


def opencv_fast(image: np.ndarray, threshold: int) -> np.ndarray:
    """OpenCV's planar FAST-9 (with NMS) as ``[N, 2]`` pixel positions."""
    fd = cv2.FastFeatureDetector_create(threshold, True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)
    return np.array([k.pt for k in fd.detect(image)], dtype=np.float64).reshape(-1, 2)


# detect ------------------------------------------------------------------------------


def _add_detect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("detect", help="detect corners in one image")
    p.add_argument("image", help="image file (any format OpenCV reads)")
    p.add_argument("--calib", required=True, help="calibration file (OCamCalib, ...)")
    add_detector_options(p)
    p.add_argument("-o", "--output", help="write an overlay PNG of the detections")
    p.add_argument("--json", help="write the keypoints as JSON")
    p.add_argument("--mask", metavar="PNG", help="detection mask image (non-zero = detect)")
    p.add_argument("--auto-mask", action="store_true",
                   help="estimate the image circle from the image, detect inside")  # fmt: skip
    p.add_argument("--compare", action="store_true",
                   help="overlay OpenCV FAST and ours side by side with counts")  # fmt: skip


def _run_detect(a: argparse.Namespace) -> int:
    model = load_model(a.calib)
    image = cv2.imread(a.image, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise SphereFastError(f"cannot read image {a.image}")
    mask = None
    if a.mask:
        mask = load_mask(a.mask, model.size_hw)
    elif a.auto_mask:
        mask = image_circle_mask(to_gray_u8(image, model.size_hw))
    det = detector_from_args(model, a, mask=mask)
    gray = det.detect  # validated inside detect
    t0 = time.perf_counter()
    kps = gray(image)
    dt = time.perf_counter() - t0
    print(f"{len(kps)} keypoints ({det.ring}, t={det.threshold}, n={det.n}, {det.device}) "
          f"in {dt * 1e3:.1f} ms{' [truncated]' if kps.truncated else ''}")  # fmt: skip
    if a.json:
        Path(a.json).write_text(json.dumps({
            "image": a.image, "settings": det.settings,
            "xy": kps.xy.tolist(), "bearings": kps.bearings.tolist(), "scores": kps.scores.tolist(),
        }))  # fmt: skip
    if a.output:
        g = image if image.ndim == 2 else cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2GRAY)
        ours = draw_keypoints(g, kps.xy, label=f"spherefast {det.ring}: {len(kps)}")
        if a.compare:
            ocv = opencv_fast(g, det.threshold)
            left = draw_keypoints(g, ocv, label=f"OpenCV FAST: {len(ocv)}")
            ours = side_by_side(left, ours)
            print(f"OpenCV FAST: {len(ocv)} keypoints")
        cv2.imwrite(a.output, ours)
        print(f"wrote {a.output}")
    return 0


# demo --------------------------------------------------------------------------------


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="render a synthetic 190-degree fisheye scene and compare")
    p.add_argument("-o", "--output", default="spherefast_demo.png", help="side-by-side PNG")
    p.add_argument("--size", type=int, default=640, help="image size (square), px")
    p.add_argument("--device", default=None)
    p.add_argument("--threshold", type=int, default=20)


def _run_demo(a: argparse.Namespace) -> int:
    from .evaluation.render import render
    from .evaluation.scenes import checkerboard_room

    model = EquidistantModel.from_fov(190.0, size_hw=(a.size, a.size))
    print(f"rendering a checkerboard room through an ideal 190-degree lens ({a.size}x{a.size})")
    view = render(model, checkerboard_room(seed=1), supersample=4, blur_sigma=0.6,
                  noise_sigma=1.0, seed=1)  # fmt: skip
    truth = view.corners_xy[view.corners_visible]
    planar = SphereFast(model, threshold=a.threshold, ring="planar", device=a.device)
    ours = SphereFast(model, threshold=a.threshold, device=a.device)
    kp_planar, kp_ours = planar.detect(view.image), ours.detect(view.image)

    def near(xy: np.ndarray, tol: float = 3.0) -> int:
        if len(xy) == 0 or len(truth) == 0:
            return 0
        d = np.linalg.norm(truth[:, None, :] - xy[None, :, :], axis=2)
        return int((d.min(axis=1) <= tol).sum())

    rows = [("planar FAST (OpenCV-equivalent)", kp_planar), (f"spherefast ({ours.ring})", kp_ours)]
    print(f"{len(truth)} true corners visible")
    for name, k in rows:
        print(f"  {name:34s} {len(k):5d} keypoints, {near(k.xy):4d} true corners within 3 px")
    left = draw_keypoints(
        view.image,
        kp_planar.xy,
        truth_xy=truth,
        label=f"planar FAST: {len(kp_planar)} kp, {near(kp_planar.xy)} hits",
    )
    right = draw_keypoints(
        view.image,
        kp_ours.xy,
        truth_xy=truth,
        label=f"spherefast: {len(kp_ours)} kp, {near(kp_ours.xy)} hits",
    )
    # an 8x zoom at the rim (70-95 degrees incidence), where the two differ most
    box = (int(a.size * 0.80), int(a.size * 0.42), max(24, a.size // 8))
    zooms = [
        zoom_panel(view.image, k.xy, truth, box, scale=8, label=name)
        for name, k in (("planar FAST, rim x8", kp_planar), ("spherefast, rim x8", kp_ours))
    ]
    top = side_by_side(left, right)
    bottom = side_by_side(*zooms)
    pad = max(0, top.shape[1] - bottom.shape[1])
    bottom = cv2.copyMakeBorder(bottom, 6, 0, 0, pad, cv2.BORDER_CONSTANT, value=(255, 255, 255))
    cv2.imwrite(a.output, np.vstack([top, bottom[:, : top.shape[1]]]))
    print(f"wrote {a.output}")
    return 0


def zoom_panel(
    image: np.ndarray,
    xy: np.ndarray,
    truth: np.ndarray,
    box: tuple[int, int, int],
    *,
    scale: int,
    label: str,
) -> np.ndarray:
    """A magnified crop (x0, y0, size) with detections and ground truth redrawn at scale."""
    x0, y0, size = box
    crop = image[y0 : y0 + size, x0 : x0 + size]
    big = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)

    def inside(p: np.ndarray) -> np.ndarray:
        q = (np.asarray(p, np.float64).reshape(-1, 2) - [x0, y0]) * scale + (scale - 1) / 2.0
        keep = (q >= 0).all(axis=1) & (q[:, 0] < big.shape[1]) & (q[:, 1] < big.shape[0])
        return q[keep]

    return draw_keypoints(big, inside(xy), truth_xy=inside(truth), radius=4, label=label)


COMMANDS["detect"] = (_add_detect, _run_detect)
COMMANDS["demo"] = (_add_demo, _run_demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="spherefast", description="FAST corners on the sphere for fisheye cameras"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _register_optional()
    for add, _ in COMMANDS.values():
        add(sub)
    return parser


def _register_optional() -> None:
    """Subcommands defined in their own modules (evaluation, benchmarks)."""
    for module in ("spherefast_warp.evaluation.cli", "spherefast_warp.bench"):
        try:
            mod = __import__(module, fromlist=["register"])
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            continue
        mod.register(COMMANDS)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command][1](args)
    except SphereFastError as exc:
        print(f"spherefast: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("spherefast: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
