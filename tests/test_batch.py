"""detect_batch gives exactly what detect gives, frame by frame, in order."""

from __future__ import annotations

import numpy as np
from conftest import smooth_noise

from spherefast_warp import EquidistantModel, SphereFast


def test_batch_equals_single_detections(device):
    lens = EquidistantModel.from_fov(190.0, size_hw=(96, 128), margin_px=2.0)
    det = SphereFast(lens, ring="constant", device=device)
    frames = [smooth_noise(lens.size_hw, s) for s in range(7)]
    single = [det.detect(f) for f in frames]
    batch = det.detect_batch(frames)
    assert len(batch) == 7
    for a, b in zip(single, batch):
        np.testing.assert_array_equal(a.pixels, b.pixels)
        np.testing.assert_array_equal(a.scores, b.scores)
    assert sum(len(k) for k in batch) > 50
    assert det.detect_batch([]) == []


def test_batch_takes_per_frame_overrides_as_detect_does(device):
    """The service batches requests that share overrides: same results as one by one."""
    lens = EquidistantModel.from_fov(190.0, size_hw=(96, 128), margin_px=2.0)
    det = SphereFast(lens, device=device)
    frames = [smooth_noise(lens.size_hw, 10 + s) for s in range(4)]
    options = {"threshold": 30, "n": 12, "max_keypoints": 20}
    single = [det.detect(f, **options) for f in frames]
    batch = det.detect_batch(frames, **options)
    for a, b in zip(single, batch):
        np.testing.assert_array_equal(a.xy, b.xy)
        np.testing.assert_array_equal(a.bearings, b.bearings)
        assert (a.truncated, a.total) == (b.truncated, b.total)
    assert any(k.truncated for k in batch) and all(len(k) <= 20 for k in batch)
