"""``SphereFast(model, mask="auto")``: the valid region is fitted to the frames as they come."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import smooth_noise

from spherefast_warp import EquidistantModel, ParameterError, SphereFast


@pytest.fixture(scope="module")
def lens() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, size_hw=(160, 200), margin_px=-12.0)


def _fisheye_frame(lens: EquidistantModel, seed: int, radius: float) -> np.ndarray:
    """Textured inside a circle of ``radius`` px, a hard black border and a dim halo."""
    h, w = lens.size_hw
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy = lens.principal_point_xy
    r = np.hypot(xx - cx, yy - cy)
    img = smooth_noise((h, w), seed).astype(np.float64)
    img = np.where(r <= radius, 40 + 0.8 * img, np.where(r <= radius + 3, 18.0, 0.0))
    return np.rint(img).astype(np.uint8)


def test_auto_mask_keeps_detections_off_the_black_border(lens):
    frames = [_fisheye_frame(lens, s, radius=64.0) for s in range(4)]
    plain = SphereFast(lens, device="cpu", threshold=12)
    auto = SphereFast(lens, device="cpu", threshold=12, mask="auto")
    cx, cy = lens.principal_point_xy
    for frame in frames:
        a = auto.detect(frame)
    p = plain.detect(frames[-1])
    # the border is at 64 px; the region stops a ring reach inside it (~58 px)
    rim = lambda k: int((np.hypot(k.xy[:, 0] - cx, k.xy[:, 1] - cy) > 62.0).sum())  # noqa: E731
    assert rim(p) > 5, "without a mask the border should make false corners"
    assert rim(a) == 0
    assert auto.valid_region is not None and auto.valid_region.source == "frames"
    assert plain.valid_region is None
    inside = (np.hypot(p.xy[:, 0] - cx, p.xy[:, 1] - cy) < 50.0).sum()
    inside_auto = (np.hypot(a.xy[:, 0] - cx, a.xy[:, 1] - cy) < 50.0).sum()
    assert inside_auto == inside, "the region must not cost corners well inside the circle"


def test_auto_mask_combines_with_a_per_call_mask(lens):
    frame = _fisheye_frame(lens, 9, radius=64.0)
    det = SphereFast(lens, device="cpu", threshold=12, mask="auto")
    det.detect(frame)
    half = np.zeros(lens.size_hw, np.uint8)
    half[:, : lens.size_hw[1] // 2] = 1
    k = det.detect(frame, mask=half)
    assert len(k) > 0 and (k.pixels[:, 0] < lens.size_hw[1] // 2).all()


def test_an_unknown_mask_word_is_refused(lens):
    with pytest.raises(ParameterError, match='mask must be an .H, W. array, None or "auto"'):
        SphereFast(lens, device="cpu", mask="circle")
