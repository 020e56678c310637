"""Automatic valid regions on the real fisheye and catadioptric sets of ../shared/datasets.

No set carries a true mask, so the checks are what any correct mask satisfies: it is
neither the whole frame nor empty, and its border lies where the image intensity drops
(bright inside, dark outside, on the per-pixel maximum of the set's frames). Each set is
fitted on all its frames and on its first frame alone (a one-image ``detect``).
"""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import pytest

from spherefast_warp.camera import load
from spherefast_warp.errors import CalibrationWarning
from spherefast_warp.evaluation.datasets import load_toolbox_set
from spherefast_warp.image_circle import brightest
from spherefast_warp.valid_region import valid_region

#: set -> (calibration: a file under the set's folder or "toolbox", image glob)
SETS = {
    "ocamcalib-toolbox-samples/Fisheye2": ("toolbox", "images/*.jpg"),
    "ocamcalib-toolbox-samples/KaidanOmni": ("toolbox", "images/*.jpg"),
    "kodak-pixpro-sp360": ("calib_results_kodak.txt", "images/*.jpg"),
    "vivekmudgal-fisheye-webcam": ("calib_results.txt", "calib_images/*.jpg"),
    "jingdongzhang-fisheye-752x480": ("calib_results.txt", "images/*.jpg"),
    "matsuren-dscamera-doublesphere": ("calibration.json", "sample.jpg"),
}


def _load(root, name):
    folder = root / name
    calib, pattern = SETS[name]
    if not folder.is_dir():
        pytest.skip(f"{folder} not present")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        model = (
            load_toolbox_set(folder.name, root).model
            if calib == "toolbox"
            else load(folder / calib)
        )
    files = sorted(folder.glob(pattern))
    return model, [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]


def _across(image, centre, radius, offset_px):
    """Grey levels of ``image`` on the circle ``radius + offset_px``, where in the frame."""
    h, w = image.shape
    ang = np.linspace(0.0, 2 * math.pi, 720, endpoint=False)
    x = np.round(centre[0] + (radius + offset_px) * np.cos(ang)).astype(int)
    y = np.round(centre[1] + (radius + offset_px) * np.sin(ang)).astype(int)
    seen = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    return image[y[seen], x[seen]].astype(np.float64), seen


@pytest.mark.parametrize("name", sorted(SETS))
@pytest.mark.parametrize("first_only", [False, True], ids=["all-frames", "first-frame"])
def test_the_mask_ends_where_the_image_does(shared_datasets, name, first_only):
    model, frames = _load(shared_datasets, name)
    shots = frames[:1] if first_only else frames
    region = valid_region(model, shots)
    if first_only and region.source == "calibration":
        # one frame may be too dark at the rim to fit (a single webcam frame): the
        # fallback must then be the calibration's region, never an invented circle
        assert "using the calibration alone" in region.note
        return
    assert region.source == "frames", region.note
    assert 0.2 < region.mask.mean() < 0.98
    c = region.outer
    top = brightest(shots)
    inside, seen = _across(top, c.centre_xy, c.radius_px, -8.0)
    outside, _ = _across(top, c.centre_xy, c.radius_px, +8.0)
    assert seen.mean() > 0.1
    # where the rim is in the frame, the image is bright inside and dark outside it
    assert np.median(outside) <= 0.33 * np.median(inside)
    assert np.median(inside) - np.median(outside) > 20
    if c.centre_xy is not None:
        off = math.hypot(
            c.centre_xy[0] - model.principal_point_xy[0],
            c.centre_xy[1] - model.principal_point_xy[1],
        )
        assert off < 0.05 * c.radius_px + 4.0


def test_the_catadioptric_blind_spot_is_masked(shared_datasets):
    model, frames = _load(shared_datasets, "ocamcalib-toolbox-samples/KaidanOmni")
    region = valid_region(model, frames)
    spot = region.inner
    assert spot is not None
    top = brightest(frames).astype(np.float64)
    cx, cy = (int(round(v)) for v in spot.centre_xy)
    assert not region.area[cy, cx]
    # the masked centre is dark, the ring of scene just outside the hull is not
    hull = np.zeros(top.shape, np.uint8)
    cv2.fillConvexPoly(hull, np.round(spot.outline_xy).astype(np.int32), 1)
    band = cv2.dilate(hull, np.ones((15, 15), np.uint8)).astype(bool) & ~hull.astype(bool)
    assert np.median(top[hull.astype(bool)]) < 0.5 * np.median(top[band])
    assert spot.radius_px < 0.5 * region.outer.radius_px
