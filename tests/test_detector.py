"""Detector API: OpenCV parity in planar mode, validation, threads, masks, truncation."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest
from conftest import smooth_noise

from spherefast_warp import (
    DeviceError,
    EquidistantModel,
    ImageShapeError,
    OCamModel,
    ParameterError,
    SphereFast,
    build_lut,
)


@pytest.fixture(scope="module")
def lens() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, size_hw=(120, 160), margin_px=-60.0)


def _opencv(img: np.ndarray, t: int) -> dict[tuple[int, int], float]:
    fd = cv2.FastFeatureDetector.create(t, True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)
    return {(int(p.pt[0]), int(p.pt[1])): p.response for p in fd.detect(img)}


def _assert_opencv_parity(det: SphereFast, img: np.ndarray, t: int) -> int:
    kps = det.detect(img, threshold=t)
    ours = {(int(x), int(y)): float(s) for (x, y), s in zip(kps.pixels, kps.scores)}
    ref = _opencv(img, t)
    # OpenCV tests rows/columns 3 .. size-4; so does the planar mask (the whole ring inside)
    assert set(ours) == set(ref)
    assert all(ours[p] == ref[p] for p in ref)
    return len(ref)


def test_planar_equals_opencv_fast9_on_random_images(lens, device):
    det = SphereFast(lens, ring="planar", device=device)
    assert det.lut.mask.sum() == (120 - 6) * (160 - 6)  # margin < 0: every ray valid
    total = sum(_assert_opencv_parity(det, smooth_noise(lens.size_hw, s), 12 + s) for s in range(6))
    assert total > 100


def test_planar_equals_opencv_on_real_images(shared_datasets, device):
    for calib, image in [
        (
            "vivekmudgal-fisheye-webcam/calib_results.txt",
            "vivekmudgal-fisheye-webcam/calib_images/cal5.jpg",
        ),
        ("kodak-pixpro-sp360/calib_results_kodak.txt", "kodak-pixpro-sp360/images/image2.jpg"),
    ]:
        model = OCamModel.from_file(shared_datasets / calib)
        img = cv2.imread(str(shared_datasets / image), cv2.IMREAD_GRAYSCALE)
        det = SphereFast(model, ring="planar", device=device)
        # compare where the lens model is valid everywhere (true for these files)
        assert det.lut.mask.sum() == (img.shape[0] - 6) * (img.shape[1] - 6)
        for t in (10, 25, 40):
            assert _assert_opencv_parity(det, img, t) > 0


def test_results_are_sorted_immutable_and_have_unit_bearings(lens):
    det = SphereFast(lens, ring="constant", device="cpu")
    kps = det.detect(smooth_noise(lens.size_hw, 1))
    assert len(kps) > 10
    assert np.all(np.diff(kps.scores) <= 0)
    np.testing.assert_allclose(np.linalg.norm(kps.bearings, axis=1), 1.0, atol=1e-6)
    with pytest.raises(ValueError):
        kps.xy[0, 0] = 1.0
    b, _ = lens.unproject(kps.xy.astype(np.float64))
    np.testing.assert_allclose(kps.bearings, b, atol=1e-6)


def test_bgr_and_float_images_convert(lens):
    det = SphereFast(lens, ring="circle", device="cpu")
    gray = smooth_noise(lens.size_hw, 2)
    bgr = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    a, b = det.detect(gray), det.detect(bgr)
    c = det.detect(gray.astype(np.float64))
    np.testing.assert_array_equal(a.pixels, b.pixels)
    np.testing.assert_array_equal(a.pixels, c.pixels)


def test_max_keypoints_truncates_to_the_best(lens):
    img = smooth_noise(lens.size_hw, 4)
    full = SphereFast(lens, ring="planar", device="cpu").detect(img)
    top = SphereFast(lens, ring="planar", device="cpu", max_keypoints=5).detect(img)
    assert len(top) == 5 and top.truncated and top.total == len(full) and not full.truncated
    np.testing.assert_array_equal(top.pixels, full.pixels[:5])


def test_user_mask_excludes_pixels(lens):
    mask = np.ones(lens.size_hw, np.uint8)
    mask[:, :80] = 0
    det = SphereFast(lens, ring="planar", device="cpu", mask=mask)
    kps = det.detect(smooth_noise(lens.size_hw, 5))
    assert len(kps) > 0 and kps.pixels[:, 0].min() >= 80


def test_concurrent_detect_calls_agree(lens):
    det = SphereFast(lens, ring="constant", device="cpu")
    imgs = [smooth_noise(lens.size_hw, s) for s in range(4)]
    expected = [det.detect(im).pixels for im in imgs]
    errors: list[str] = []

    def worker(i: int) -> None:
        for _ in range(5):
            got = det.detect(imgs[i]).pixels
            if not np.array_equal(got, expected[i]):
                errors.append(f"thread {i} got a different result")

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
    assert errors == [] and not any(th.is_alive() for th in threads)


def test_single_thread_and_banded_cpu_agree(lens):
    img = smooth_noise(lens.size_hw, 6)
    one = SphereFast(lens, ring="lens", device="cpu", threads=1).detect(img)
    four = SphereFast(lens, ring="lens", device="cpu", threads=4).detect(img)
    np.testing.assert_array_equal(one.pixels, four.pixels)
    np.testing.assert_array_equal(one.scores, four.scores)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"threshold": 0}, "threshold must be in 1..254"),
        ({"threshold": 255}, "threshold must be in 1..254"),
        ({"threshold": 2.5}, "threshold must be an integer"),
        ({"n": 8}, r"n must be in 9..16, got 8"),
        ({"n": 9.0}, r"n must be an integer"),
        ({"n": 17}, r"n must be in 9..16"),
        ({"ring": "hexagon"}, "ring must be one of auto, .*planar.*, got 'hexagon'"),
        ({"nonmax": 1}, "nonmax must be true or false"),
        ({"treshold": 20}, "unknown detector option.*'treshold'"),
        ({"rc": 0.5}, "rc must be in 1..32"),
        ({"k": -1.0}, "k must be in 0..1e"),
        ({"merge": float("nan")}, "merge must be in 0..4"),
        ({"max_keypoints": 0}, "max_keypoints must be in 1..10000000"),
        ({"apex_shift": 3.0}, "apex_shift must be in 0..1.5"),
        ({"mask": np.ones((10, 10))}, r"mask is 10x10 but the camera is 160x120"),
    ],
)
def test_bad_options_raise_parameter_error(kwargs, match, lens):
    with pytest.raises(ParameterError, match=match):
        SphereFast(lens, device="cpu", **kwargs)


def test_bad_model_and_device(lens):
    with pytest.raises(ParameterError, match="model must be a CameraModel"):
        SphereFast("calib.txt", device="cpu")  # type: ignore[arg-type]
    with pytest.raises(DeviceError, match="'tpu:3'"):
        SphereFast(lens, device="tpu:3")


@pytest.mark.parametrize(
    ("image", "match"),
    [
        (
            np.zeros((100, 160), np.uint8),
            r"image is 160x100 but the detector was built for 160x120",
        ),
        (np.zeros((120, 160, 2), np.uint8), "HxW gray or HxWx3"),
        (np.zeros((120,), np.uint8), "HxW gray or HxWx3"),
        (np.full((120, 160), 300, np.int32), r"values in \[300, 300\]"),
        (np.full((120, 160), np.nan), "non-finite"),
        (np.zeros((120, 160), bool), "not convertible"),
        ([[1, 2], [3, 4]], "must be a numpy array"),
    ],
)
def test_bad_images_raise_image_shape_error(image, match, lens):
    det = SphereFast(lens, ring="planar", device="cpu")
    with pytest.raises(ImageShapeError, match=match):
        det.detect(image)


def test_per_call_overrides_are_validated(lens):
    det = SphereFast(lens, ring="planar", device="cpu")
    img = smooth_noise(lens.size_hw, 0)
    with pytest.raises(ParameterError, match="threshold"):
        det.detect(img, threshold=0)
    with pytest.raises(ParameterError, match="n must be in 9..16"):
        det.detect(img, n=20)
    with pytest.raises(ParameterError, match="ring cannot change per call"):
        det.detect(img, ring="circle")
    assert len(det.detect(img, threshold=60)) < len(det.detect(img, threshold=10))


def test_lut_of_another_size_is_rejected(lens):
    other = EquidistantModel.from_fov(190.0, size_hw=(60, 80))
    with pytest.raises(ParameterError, match="LUT was built for"):
        SphereFast(lens, device="cpu", lut=build_lut(other, ring="planar"))


def test_lut_memory_is_reported(lens):
    det = SphereFast(lens, ring="constant", device="cpu")
    assert det.settings["lut_bytes_per_pixel"] == 12.0  # affine layout: 6 x int16 per pixel
    assert SphereFast(lens, ring="circle", device="cpu").lut.nbytes == 64


def test_a_detector_that_could_test_no_pixel_is_refused(lens):
    with pytest.raises(ParameterError, match="no pixel of the 160x120 image can be tested"):
        SphereFast(lens, device="cpu", mask=np.zeros(lens.size_hw, np.uint8))


def test_a_camera_too_large_to_table_is_refused():
    from spherefast_warp import CalibrationError

    with pytest.raises(CalibrationError, match="more than the 67108864"):
        EquidistantModel.from_fov(190.0, size_hw=(10000, 10000))


@pytest.mark.parametrize("ring", ["planar", "shape", "circle"])
def test_scores_follow_their_documented_definition(ring, lens):
    """README "Scores": score = min |s - c| over the best arc - 1; planar: >= threshold
    (OpenCV's score); interpolated: > threshold - 1, and a corner at every lower threshold."""
    img = smooth_noise(lens.size_hw, 3)
    det = SphereFast(lens, ring=ring, device="cpu", merge=0.0, apex_shift=0.0, nonmax=False)
    kps = det.detect(img, threshold=20)
    assert len(kps) > 50
    assert (kps.scores > 20 - 1).all()
    if ring == "planar":
        assert (kps.scores >= 20).all()
        assert np.array_equal(kps.scores, np.round(kps.scores))
    # every keypoint is still a corner at the largest integer threshold below score + 1
    for t in (21, 25, 30):
        at_t = det.detect(img, threshold=t)
        expected = {tuple(p) for p, s in zip(kps.pixels.tolist(), kps.scores) if s + 1 > t}
        assert {tuple(p) for p in at_t.pixels.tolist()} == expected


@pytest.mark.parametrize(
    ("mask", "match"),
    [
        (np.uint8(1), "got 0-D shape"),
        ("abc", 'None or "auto"'),
        ([1, 2, 3], "got 1-D shape"),
        (np.ones((120, 160, 3)), "has 3 channels"),
    ],
)
def test_bad_masks_are_typed_errors_at_construction_and_per_call(mask, match, lens):
    """Reliability issue item 12: a scalar, string, 1-D or 3-channel mask is a clear error."""
    with pytest.raises(ParameterError, match=match):
        SphereFast(lens, device="cpu", mask=mask)
    det = SphereFast(lens, ring="planar", device="cpu")
    per_call = "must be" if isinstance(mask, str) else match
    with pytest.raises(ParameterError, match=per_call):
        det.detect(np.zeros(lens.size_hw, np.uint8), mask=mask)


def test_capture_gate_keeps_a_capture_apart_from_every_detection():
    """A CUDA graph capture waits for detections in flight and holds new ones off (on the
    GPU, Warp refuses stream synchronisation anywhere on the device during a capture)."""
    import threading

    from spherefast_warp.detector import _CaptureGate

    gate, events = _CaptureGate(), []
    inside, release = threading.Event(), threading.Event()

    def detection() -> None:
        with gate.use():
            events.append("use")
            inside.set()
            release.wait(5)
            events.append("use done")

    def capture() -> None:
        with gate.capture():
            events.append("capture")

    t1 = threading.Thread(target=detection)
    t1.start()
    inside.wait(5)
    t2 = threading.Thread(target=capture)
    t2.start()
    t2.join(0.2)
    assert t2.is_alive(), "the capture must wait for the detection in flight"
    release.set()
    t1.join(5)
    t2.join(5)
    assert events == ["use", "use done", "capture"]
