"""OpenCV interop: ``Keypoints.to_cv2`` and the Feature2D-style adapter (detect, compute,
detectAndCompute with ORB and SIFT, matching two shifted frames)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import smooth_noise

from spherefast_warp import (
    EquidistantModel,
    ImageShapeError,
    Keypoints,
    ParameterError,
    SphereFast,
    SphereFastFeature2D,
)

SIZE_HW = (240, 320)
SHIFT_XY = (3, 2)  # frame b shows the scene 3 px right and 2 px down of frame a
#: Mean radius of OpenCV's Bresenham circle: 4 points at 3 px, 8 at sqrt(10), 4 at sqrt(8).
PLANAR_RADIUS = (4 * 3 + 8 * np.sqrt(10) + 4 * np.sqrt(8)) / 16


@pytest.fixture(scope="module")
def lens() -> EquidistantModel:
    # margin < 0: every ray valid, so the planar ring tests what OpenCV tests
    return EquidistantModel.from_fov(190.0, size_hw=SIZE_HW, margin_px=-200.0)


@pytest.fixture(scope="module")
def frames() -> tuple[np.ndarray, np.ndarray]:
    """Two crops of one textured scene: b is a moved by SHIFT_XY."""
    h, w = SIZE_HW
    scene = smooth_noise((h + 20, w + 20), seed=5, blur=2.0)
    dx, dy = SHIFT_XY
    return scene[10 : 10 + h, 10 : 10 + w], scene[10 - dy : 10 - dy + h, 10 - dx : 10 - dx + w]


def _keypoints(n: int) -> Keypoints:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (n, 2)).astype(np.float32)
    return Keypoints(
        xy=xy,
        bearings=np.tile(np.float32([0, 0, 1]), (n, 1)),
        scores=np.sort(rng.uniform(20, 90, n)).astype(np.float32)[::-1],
        pixels=np.rint(xy).astype(np.int32),
        truncated=False,
        total=n,
        image_size_hw=(100, 100),
    )


# Keypoints.to_cv2 / select ------------------------------------------------------------


def test_to_cv2_carries_position_score_and_index():
    kps = _keypoints(5)
    cv = kps.to_cv2()
    assert len(cv) == 5
    np.testing.assert_array_equal(np.array([k.pt for k in cv], np.float32), kps.xy)
    np.testing.assert_array_equal(np.array([k.response for k in cv], np.float32), kps.scores)
    assert [k.size for k in cv] == [7.0] * 5  # OpenCV FAST's size
    assert [k.angle for k in cv] == [-1.0] * 5
    assert [k.octave for k in cv] == [0] * 5
    assert [k.class_id for k in cv] == [0, 1, 2, 3, 4]


def test_to_cv2_takes_one_size_per_keypoint():
    sizes = [6.5, 7.0, 8.25]
    assert [k.size for k in _keypoints(3).to_cv2(sizes)] == sizes
    assert [k.size for k in _keypoints(3).to_cv2(9)] == [9.0] * 3
    assert Keypoints.empty((4, 4)).to_cv2() == []


@pytest.mark.parametrize(
    ("size", "match"),
    [
        ([7.0, 7.0], r"\[N\] = \[3\] numbers .* got shape \(2,\)"),
        (0.0, "positive pixels, got 0"),
        ([7.0, np.nan, 7.0], "positive pixels, got nan"),
    ],
)
def test_to_cv2_rejects_bad_sizes(size, match):
    with pytest.raises(ParameterError, match=match):
        _keypoints(3).to_cv2(size)


def test_select_keeps_rows_in_the_given_order():
    kps = _keypoints(6)
    sub = kps.select([4, 1])
    np.testing.assert_array_equal(sub.xy, kps.xy[[4, 1]])
    np.testing.assert_array_equal(sub.scores, kps.scores[[4, 1]])
    np.testing.assert_array_equal(sub.pixels, kps.pixels[[4, 1]])
    assert (len(sub), sub.total, sub.truncated) == (2, 6, False)
    assert len(kps.select(kps.scores > 50)) == int((kps.scores > 50).sum())
    with pytest.raises(ValueError):
        sub.xy[0, 0] = 1.0  # still immutable


# the adapter ---------------------------------------------------------------------------


def test_planar_detect_is_opencv_fast(lens, frames):
    """The planar ring through the adapter gives what cv2.FastFeatureDetector gives:
    the same points, scores and keypoint size."""
    a = frames[0]
    ours = SphereFastFeature2D(SphereFast(lens, ring="planar", threshold=20, device="cpu"))
    fd = cv2.FastFeatureDetector.create(20, True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)

    def table(kps):
        return sorted((k.pt, k.response, k.size, k.octave) for k in kps)

    got = ours.detect(a)
    assert len(got) > 200
    assert table(got) == table(fd.detect(a))
    assert [k.response for k in got] == sorted((k.response for k in got), reverse=True)


def test_detect_honours_a_per_call_mask(lens, frames):
    f2d = SphereFastFeature2D(SphereFast(lens, device="cpu"))
    mask = np.zeros(SIZE_HW, np.uint8)
    mask[:, : SIZE_HW[1] // 2] = 255
    full, left = f2d.detect(frames[0]), f2d.detect(frames[0], mask)
    assert 0 < len(left) < len(full)
    assert max(k.pt[0] for k in left) < SIZE_HW[1] // 2 + 2  # apex shift moves < 2 px
    cut, _ = f2d.detectAndCompute(frames[0], mask)
    assert {k.pt for k in cut} <= {k.pt for k in left}


def test_orb_compute_returns_only_the_kept_keypoints(lens, frames):
    f2d = SphereFastFeature2D(SphereFast(lens, ring="planar", device="cpu"))
    detected = f2d.detect(frames[0])
    kept, des = f2d.compute(frames[0], detected)
    h, w = SIZE_HW
    edge = 31  # ORB's default edgeThreshold
    assert 0 < len(kept) < len(detected)
    assert des.shape == (len(kept), 32) and des.dtype == np.uint8
    assert all(edge <= k.pt[0] < w - edge and edge <= k.pt[1] < h - edge for k in kept)
    # the kept ones are the detected ones away from the border, their class_id intact
    inside = [k for k in detected if edge <= k.pt[0] < w - edge and edge <= k.pt[1] < h - edge]
    assert sorted(k.class_id for k in kept) == sorted(k.class_id for k in inside)
    assert all(detected[k.class_id].pt == k.pt for k in kept)


@pytest.mark.parametrize(
    ("descriptor", "norm", "width"),
    [
        (None, cv2.NORM_HAMMING, 32),
        (cv2.SIFT_create(), cv2.NORM_L2, 128),
        ("sphere", cv2.NORM_HAMMING, 32),
    ],
    ids=["orb", "sift", "sphere"],
)
def test_two_shifted_frames_match(lens, frames, descriptor, norm, width):
    f2d = SphereFastFeature2D(SphereFast(lens, device="cpu"), descriptor)
    assert f2d.defaultNorm() == norm and f2d.descriptorSize() == width
    kp_a, des_a = f2d.detectAndCompute(frames[0])
    kp_b, des_b = f2d.detectAndCompute(frames[1])
    matches = cv2.BFMatcher(norm, crossCheck=True).match(des_a, des_b)
    assert len(matches) > 200
    moved = np.array([np.subtract(kp_b[m.trainIdx].pt, kp_a[m.queryIdx].pt) for m in matches])
    right = np.hypot(*(moved - SHIFT_XY).T) < 1.5
    assert right.mean() > 0.9, f"{right.mean():.2f} of {len(matches)} matches moved by {SHIFT_XY}"


def test_describe_maps_descriptors_back_to_bearings(lens, frames):
    det = SphereFast(lens, device="cpu")
    f2d = SphereFastFeature2D(det)
    kps, des = f2d.describe(frames[0])
    kp_cv, des_cv = f2d.detectAndCompute(frames[0])
    full = det.detect(frames[0])
    assert 0 < len(kps) < len(full)  # ORB dropped the border ones
    np.testing.assert_array_equal(des, des_cv)
    np.testing.assert_array_equal(kps.xy, np.array([k.pt for k in kp_cv], np.float32))
    index = [k.class_id for k in kp_cv]
    np.testing.assert_array_equal(kps.bearings, full.bearings[index])
    assert list(kps.scores) == sorted(kps.scores, reverse=True)


def test_sphere_descriptor_in_the_adapter(lens, frames):
    det = SphereFast(lens, device="cpu")
    f2d = SphereFastFeature2D(det, "sphere")
    assert f2d.getDefaultName() == "Feature2D.SphereFast+sphere-brief-256"
    assert f2d.descriptorType() == cv2.CV_8U and f2d.defaultNorm() == cv2.NORM_HAMMING
    kps, des = f2d.describe(frames[0])
    kp_cv, des_cv = f2d.detectAndCompute(frames[0])
    np.testing.assert_array_equal(des, des_cv)
    assert des.shape == (len(kps), 32) and len(kps) > 100
    assert all(0.0 <= k.angle < 360.0 for k in kp_cv)  # oriented, unlike FAST's -1
    # compute() takes any cv2.KeyPoint, and drops one outside the image
    extra = [*kp_cv[:3], cv2.KeyPoint(-50.0, -50.0, 7.0)]
    kept, d3 = f2d.compute(frames[0], extra)
    assert len(kept) == 3 and d3.shape == (3, 32)
    np.testing.assert_array_equal(d3, des_cv[:3])
    assert f2d.compute(frames[0], []) == ([], None)


def test_to_cv2_takes_angles():
    kps = _keypoints(3)
    assert [k.angle for k in kps.to_cv2(angles=[10.0, 20.0, 350.0])] == [10.0, 20.0, 350.0]
    with pytest.raises(ParameterError, match="angles must be"):
        kps.to_cv2(angles=[1.0])


def test_keypoint_size_is_the_ring_diameter_at_its_pixel(lens, frames):
    det = SphereFast(lens, ring="constant", device="cpu")
    kps = det.detect(frames[0])
    cv = SphereFastFeature2D(det).detect(frames[0])
    radius = det.lut.radius_px[kps.pixels[:, 1], kps.pixels[:, 0]]
    np.testing.assert_allclose([k.size for k in cv], 7.0 * radius / PLANAR_RADIUS, rtol=1e-6)
    sizes = np.array([k.size for k in cv])
    assert sizes.min() < 7.0 < sizes.max()  # a sphere ring changes size over the image


def test_radial_layout_uses_the_size_at_the_axis(lens, frames):
    det = SphereFast(lens, ring="constant", layout="radial", device="cpu")
    sizes = [k.size for k in SphereFastFeature2D(det).detect(frames[0])]
    assert len(sizes) > 100
    np.testing.assert_allclose(sizes, 7.0 * det.lut.rc / PLANAR_RADIUS, rtol=1e-6)


def test_a_blank_image_gives_no_keypoints_and_no_descriptors(lens):
    f2d = SphereFastFeature2D(SphereFast(lens, device="cpu"))
    blank = np.zeros(SIZE_HW, np.uint8)
    assert f2d.detectAndCompute(blank) == ([], None)  # OpenCV's answer
    kps, des = f2d.describe(blank)
    assert len(kps) == 0 and des.shape == (0, 32) and des.dtype == np.uint8


def test_float_and_bgr_frames_give_the_same_keypoints(lens, frames):
    f2d = SphereFastFeature2D(SphereFast(lens, device="cpu"))
    a = frames[0]
    want = [k.pt for k in f2d.detect(a)]
    assert [k.pt for k in f2d.detect(a / 255.0)] == want  # scikit-image's img_as_float
    bgr = cv2.cvtColor(a, cv2.COLOR_GRAY2BGR)
    assert [k.pt for k in f2d.detectAndCompute(bgr)[0]] == [
        k.pt for k in f2d.compute(a, f2d.detect(a))[0]
    ]


def test_adapter_errors(lens):
    det = SphereFast(lens, device="cpu")
    with pytest.raises(ParameterError, match="detector must be a SphereFast, got ORB"):
        SphereFastFeature2D(cv2.ORB_create())  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="compute.*got str"):
        SphereFastFeature2D(det, "orb")
    with pytest.raises(
        ImageShapeError, match="image is 160x120 but the detector was built for 320x240"
    ):
        SphereFastFeature2D(det).detectAndCompute(np.zeros((120, 160), np.uint8))
    assert SphereFastFeature2D(det).getDefaultName() == "Feature2D.SphereFast+ORB"
