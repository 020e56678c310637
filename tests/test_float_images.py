"""Input images of every dtype: ``to_gray_u8``'s documented rule, branch by branch.

uint8 as is; other integers as grey levels 0..255; floats finite in [0, 255], read as 0..1
(times 255) when the maximum is at most 1.0, else as grey levels; anything else refused.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import smooth_noise

from spherefast_warp import EquidistantModel, ImageShapeError, SphereFast
from spherefast_warp.images import to_gray_u8


def test_uint8_is_used_as_it_is():
    img = smooth_noise((20, 30), seed=1)
    out = to_gray_u8(img)
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, img)


@pytest.mark.parametrize("dtype", [np.int16, np.uint16, np.int32, np.int64])
def test_integers_in_0_255_are_grey_levels(dtype):
    img = np.array([[0, 1, 2, 255]], dtype)
    np.testing.assert_array_equal(to_gray_u8(img), [[0, 1, 2, 255]])


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_floats_up_to_one_are_scaled_by_255(dtype):
    img = np.array([[0.0, 0.25, 0.5, 1.0]], dtype)
    np.testing.assert_array_equal(to_gray_u8(img), [[0, 64, 128, 255]])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_floats_above_one_are_grey_levels(dtype):
    img = np.array([[0.0, 0.4, 1.0, 1.6, 254.6, 255.0]], dtype)
    np.testing.assert_array_equal(to_gray_u8(img), [[0, 0, 1, 2, 255, 255]])


def test_the_boundary_max_exactly_one_is_0_1_just_above_is_levels():
    # max == 1.0: intensities (a white pixel); max a hair above 1: grey levels (dark)
    np.testing.assert_array_equal(to_gray_u8(np.array([[0.0, 0.6, 1.0]])), [[0, 153, 255]])
    np.testing.assert_array_equal(to_gray_u8(np.array([[0.0, 0.6, 1.001]])), [[0, 1, 1]])


def test_an_all_zero_float_image_is_black_either_way():
    out = to_gray_u8(np.zeros((4, 5), np.float32))
    assert out.dtype == np.uint8 and out.shape == (4, 5) and not out.any()


def test_float_bgr_0_1_is_scaled_then_converted_to_grey():
    bgr = np.random.default_rng(3).integers(0, 256, (8, 9, 3), dtype=np.uint8)
    want = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    np.testing.assert_array_equal(to_gray_u8(bgr / 255.0), want)
    np.testing.assert_array_equal(to_gray_u8(bgr.astype(np.float32)), want)


@pytest.mark.parametrize(
    ("image", "match"),
    [
        (
            np.array([[-0.5, 0.2, 1.0]]),
            r"values in \[-0.5, 1\]; a float image must hold intensities in 0..1 or grey levels in 0..255",
        ),
        (np.array([[0.0, 255.5]]), r"values in \[0, 255.5\]"),
        (np.array([[0.0, np.nan]], np.float32), "float32 has non-finite values"),
        (np.array([[0.0, np.inf]]), "non-finite values"),
        (
            np.array([[-1, 3]], np.int16),
            r"int16 has values in \[-1, 3\]; expected grey levels 0..255",
        ),
        (np.array([[0, 4096]], np.uint16), r"uint16 has values in \[0, 4096\]"),
        (np.zeros((2, 2), bool), "dtype bool is not convertible"),
        (np.zeros((2, 2), np.complex64), "dtype complex64 is not convertible"),
    ],
)
def test_anything_else_is_refused_with_its_values(image, match):
    with pytest.raises(ImageShapeError, match=match):
        to_gray_u8(image)


def test_scikit_image_style_floats_find_the_same_corners():
    """``img_as_float`` (u8 / 255) used to give 0 keypoints; now the uint8 image's."""
    lens = EquidistantModel.from_fov(190.0, size_hw=(120, 160), margin_px=-60.0)
    det = SphereFast(lens, ring="planar", device="cpu")
    img = smooth_noise(lens.size_hw, seed=7)
    want = det.detect(img)
    assert len(want) > 20
    for as_float in (img / 255.0, (img / 255.0).astype(np.float32), img.astype(np.float32)):
        got = det.detect(as_float)
        np.testing.assert_array_equal(got.pixels, want.pixels)
        np.testing.assert_array_equal(got.scores, want.scores)
