"""The ``spherefast`` command line: detect, demo, eval, bench, cache."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from .camera import EquidistantModel, load
from .config import DetectorConfig
from .detector import SphereFast
from .errors import SphereFastError
from .masks import load_mask
from .overlay import draw_keypoints, side_by_side
from .subcommands import Subcommand, add_subcommands, run
from .valid_region import ValidRegion, ring_reach_px, valid_region


def add_device_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default=None, help="cpu, cuda:0, ... (default: CUDA if present)")


def opencv_fast(image: np.ndarray, threshold: int) -> np.ndarray:
    """OpenCV's planar FAST-9 (with NMS) as ``[N, 2]`` pixel positions."""
    fd = cv2.FastFeatureDetector.create(threshold, True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)
    return np.array([k.pt for k in fd.detect(image)], dtype=np.float64).reshape(-1, 2)


# detect ------------------------------------------------------------------------------


def add_detect_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("image", help="image file (any format OpenCV reads)")
    p.add_argument(
        "--calib", required=True, help="calibration file (OCamCalib, OpenCV, ROS, Kalibr, ...)"
    )
    add_device_argument(p)
    p.add_argument("-o", "--output", help="write an overlay PNG of the detections")
    p.add_argument("--json", help="write the keypoints as JSON")
    masks = p.add_mutually_exclusive_group()
    masks.add_argument("--mask", metavar="PNG", help="detection mask image (non-zero = detect)")
    masks.add_argument(
        "--auto-mask",
        action="store_true",
        help="detect inside the valid region found from the calibration and "
        "this image (image circle, catadioptric blind spot)",
    )
    p.add_argument(
        "--write-mask",
        metavar="PNG",
        help="write the mask the detection used (255 = tested) as a PNG",
    )
    p.add_argument(
        "--compare",
        action="store_true",
        help="overlay OpenCV FAST and ours side by side with counts",
    )
    DetectorConfig.add_arguments(p)


def run_detect(a: argparse.Namespace) -> int:
    model = load(a.calib)
    image = cv2.imread(a.image, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise SphereFastError(f"cannot read image {a.image}")
    user = load_mask(a.mask, model.size_hw) if a.mask else None
    det = SphereFast(model, DetectorConfig.from_args(a), mask=user, device=a.device)
    region: ValidRegion | None = None
    if a.auto_mask:
        region = valid_region(model, image)
        region = region.for_ring(ring_reach_px(det.lut, near=_border_band(region)))
    elif user is not None:
        region = valid_region(model, user_mask=user)
    frame_mask = region.mask if region is not None and region.source != "user" else None
    t0 = time.perf_counter()
    kps = det.detect(image, mask=frame_mask)  # validated inside detect
    dt = time.perf_counter() - t0
    s = det.settings
    print(
        f"{len(kps)} keypoints ({s['ring']}, t={s['threshold']}, n={s['n']}, {s['device']}) "
        f"in {dt * 1e3:.1f} ms{' [truncated]' if kps.truncated else ''}"
    )
    if region is not None:
        print(f"mask: {describe_region(region)}")
    if a.write_mask:
        tested = det.lut.mask.astype(bool)
        if frame_mask is not None:
            tested &= frame_mask
        if not cv2.imwrite(a.write_mask, np.where(tested, 255, 0).astype(np.uint8)):
            raise SphereFastError(f"cannot write mask image {a.write_mask}")
        print(f"wrote {a.write_mask}")
    if a.json:
        Path(a.json).write_text(
            json.dumps(
                {
                    "image": a.image,
                    "settings": det.settings,
                    "mask": None if region is None else region.describe(),
                    "xy": kps.xy.tolist(),
                    "bearings": kps.bearings.tolist(),
                    "scores": kps.scores.tolist(),
                }
            )
        )
    if a.output:
        g = image if image.ndim == 2 else cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2GRAY)
        ours = draw_keypoints(g, kps.xy, label=f"spherefast {s['ring']}: {len(kps)}")
        if a.compare:
            ocv = opencv_fast(g, s["threshold"])
            left = draw_keypoints(g, ocv, label=f"OpenCV FAST: {len(ocv)}")
            ours = side_by_side(left, ours)
            print(f"OpenCV FAST: {len(ocv)} keypoints")
        cv2.imwrite(a.output, ours)
        print(f"wrote {a.output}")
    return 0


def _border_band(region: ValidRegion, width_px: float = 16.0) -> np.ndarray:
    """Pixels of the region's area within ``width_px`` of its border (where the ring's
    reach matters)."""
    return region.border_distance() <= width_px


def describe_region(region: ValidRegion) -> str:
    """One line: the mask's source, circles, shrink and the fraction of the frame kept."""
    d = region.describe()
    parts = [d["source"]]
    if d["radius_px"] is not None:
        cx, cy = d["centre_xy"]
        parts.append(f"image circle ({cx:.1f}, {cy:.1f}) r {d['radius_px']:.1f} px")
    if d["inner_radius_px"] is not None:
        parts.append(f"blind spot r {d['inner_radius_px']:.1f} px")
    if region.source != "user":
        parts.append(f"{d['shrink_px']:.1f} px inside the border")
    parts.append(f"{100 * d['mask_fraction']:.1f}% of the frame")
    line = ", ".join(parts)
    return f"{line} ({region.note})" if region.note else line


# demo --------------------------------------------------------------------------------


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--output", default="spherefast_demo.png", help="side-by-side PNG")
    p.add_argument("--size", type=int, default=640, help="image size (square), px")
    add_device_argument(p)
    DetectorConfig.add_arguments(p, title="detector (ours; planar FAST shares the per-frame ones)")


def run_demo(a: argparse.Namespace) -> int:
    from .evaluation.render import render
    from .evaluation.scenes import checkerboard_room

    model = EquidistantModel.from_fov(190.0, size_hw=(a.size, a.size))
    print(f"rendering a checkerboard room through an ideal 190-degree lens ({a.size}x{a.size})")
    view = render(
        model, checkerboard_room(seed=1), supersample=4, blur_sigma=0.6, noise_sigma=1.0, seed=1
    )
    truth = view.corners_xy[view.corners_visible]
    config = DetectorConfig.from_args(a)
    # the baseline: OpenCV's circle with our per-frame options, none of our ring's own
    flat = config.replace(ring="planar", rc=None, k=None, apex_shift=None, merge=None)
    planar = SphereFast(model, flat, device=a.device)
    ours = SphereFast(model, config, device=a.device)
    kp_planar, kp_ours = planar.detect(view.image), ours.detect(view.image)

    def near(xy: np.ndarray, tol: float = 3.0) -> int:
        if len(xy) == 0 or len(truth) == 0:
            return 0
        d = np.linalg.norm(truth[:, None, :] - xy[None, :, :], axis=2)
        return int((d.min(axis=1) <= tol).sum())

    rows = [
        ("planar FAST (OpenCV-equivalent)", kp_planar),
        (f"spherefast ({ours.settings['ring']})", kp_ours),
    ]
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


#: Every sub-command: name -> where it lives (imported only when chosen).
COMMANDS: dict[str, Subcommand] = {
    "detect": Subcommand(
        "detect corners in one image", __name__, "add_detect_arguments", "run_detect"
    ),
    "demo": Subcommand(
        "render a synthetic 190-degree fisheye scene and compare",
        __name__,
        "add_demo_arguments",
        "run_demo",
    ),
    "eval": Subcommand(
        "measure detection quality: ours vs planar FAST", "spherefast_warp.evaluation.cli"
    ),
    "eval-spread": Subcommand(
        "coverage and repeatability of each spread mode (top, grid, sphere)",
        "spherefast_warp.evaluation.spread_eval",
    ),
    "eval-match": Subcommand(
        "descriptor matching under rotation and translation: sphere vs ORB (raw, cube map)",
        "spherefast_warp.evaluation.matching",
    ),
    "bench": Subcommand("speed and LUT memory against OpenCV FAST", "spherefast_warp.bench"),
    "cache": Subcommand("the LUT disk cache: info, clear", "spherefast_warp.ring.cache_cli"),
}


def main(argv: list[str] | None = None) -> int:
    from . import __version__

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="spherefast", description="FAST corners on the sphere for fisheye cameras"
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    add_subcommands(parser, COMMANDS, argv)
    args = parser.parse_args(argv)
    try:
        return run(COMMANDS, args)
    except SphereFastError as exc:
        print(f"spherefast: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("spherefast: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
