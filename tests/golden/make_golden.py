"""Write ``detections_v0.npz``: detections of the pre-refactor detector on the demo scenes.

Run once at commit 87d9450 (the code before the configuration / device-pipeline rework)
with ``python tests/golden/make_golden.py``; ``tests/test_golden.py`` then checks that every
later version gives bit-identical keypoints (positions, scores, pixels; bearings to 1e-5 rad,
since they may come from the device's float32 unprojection). The file keeps the images
too, so the check does not depend on the renderer staying the same. Uses only the public
``SphereFast(model, **options).detect(image)`` API, which both versions share.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from spherefast_warp import EquidistantModel, SphereFast  # noqa: E402
from spherefast_warp.camera import KannalaBrandtModel, load  # noqa: E402
from spherefast_warp.evaluation.render import render  # noqa: E402
from spherefast_warp.evaluation.scenes import checkerboard_room, polygon_planes  # noqa: E402

#: (name, options) of the detector runs; each runs on every scene.
CONFIGS = [
    ("default", {}),
    ("fast12", {"n": 12}),
    ("t35", {"threshold": 35}),
    ("planar", {"ring": "planar"}),
    ("circle", {"ring": "circle", "rc": 3.5}),
    ("constant", {"ring": "constant"}),
    ("linear", {"ring": "linear"}),
    ("lens", {"ring": "lens"}),
    ("shape_nomerge", {"ring": "shape", "merge": 0.0}),
    ("shape_noshift", {"ring": "shape", "apex_shift": 0.0}),
    ("nonmax_off", {"ring": "planar", "nonmax": False, "max_keypoints": 3000}),
    ("top100", {"max_keypoints": 100}),
]


def scenes() -> dict[str, tuple[object, np.ndarray]]:
    eq = EquidistantModel.from_fov(190.0, size_hw=(480, 640))
    kb = KannalaBrandtModel(
        size_hw=(400, 400),
        fx=118.0,
        fy=117.0,
        cx=201.3,
        cy=198.6,
        k=(0.02, -0.01, 0.003, -0.0005),
    )
    room = render(
        eq, checkerboard_room(seed=1), supersample=4, blur_sigma=0.6, noise_sigma=1.0, seed=1
    )
    poly = render(
        kb, polygon_planes(seed=3), supersample=3, blur_sigma=0.6, noise_sigma=1.0, seed=3
    )
    ocam = load(HERE.parents[1] / "recordings" / "fisheye_ros2_calib.txt")
    rng = np.random.default_rng(5)
    noise = cv2.GaussianBlur(rng.uniform(0, 255, ocam.size_hw).astype(np.float32), (0, 0), 1.5)
    noise = np.rint((noise - noise.min()) / np.ptp(noise) * 255).astype(np.uint8)
    return {
        "eq190_room": (eq, room.image),
        "kb_polygons": (kb, poly.image),
        "ocam_noise": (ocam, noise),
    }


def main() -> None:
    out: dict[str, np.ndarray] = {}
    meta: dict[str, object] = {"configs": dict(CONFIGS), "scenes": {}}
    for sname, (model, image) in scenes().items():
        out[f"{sname}/image"] = image
        meta["scenes"][sname] = model.params()
        for cname, opts in CONFIGS:
            kps = SphereFast(model, device="cpu", **opts).detect(image)
            key = f"{sname}/{cname}"
            out[f"{key}/xy"] = kps.xy
            out[f"{key}/scores"] = kps.scores
            out[f"{key}/pixels"] = kps.pixels
            out[f"{key}/bearings"] = kps.bearings
            out[f"{key}/total"] = np.array([kps.total, int(kps.truncated)])
            print(f"{key}: {len(kps)} keypoints (total {kps.total})")
    out["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(HERE / "detections_v0.npz", **out)


if __name__ == "__main__":
    main()
