"""Detection masks: loading, estimating the image circle, and their use in the CLIs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from spherefast_service.process import ProcessOptions, run_process
from spherefast_warp import EquidistantModel, ParameterError, SphereFast
from spherefast_warp.cli import main
from spherefast_warp.masks import check_mask, image_circle_mask, load_mask

REC = __import__("pathlib").Path(__file__).resolve().parents[1] / "recordings"


def _disk_image(h=120, w=160, r=50, seed=0):
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    inside = np.hypot(yy - 60, xx - 80) <= r
    img[inside] = rng.integers(30, 250, size=int(inside.sum()))
    img[55:65, 75:85] = 0  # a dark object inside the circle stays inside the mask
    return img, inside


def test_image_circle_mask_recovers_the_disk_minus_the_margin():
    img, inside = _disk_image()
    mask = image_circle_mask(img, margin_px=3)
    yy, xx = np.mgrid[0:120, 0:160]
    assert mask[60, 80]  # the dark object is inside the hull
    assert not mask[np.hypot(yy - 60, xx - 80) > 48].any()
    assert mask[np.hypot(yy - 60, xx - 80) <= 45].all()


def test_image_circle_mask_of_an_all_dark_frame_keeps_everything():
    assert image_circle_mask(np.zeros((20, 30), np.uint8)).all()
    with pytest.raises(ParameterError, match="dark_level"):
        image_circle_mask(np.zeros((20, 30), np.uint8), dark_level=300)


def test_load_mask_checks_the_file_and_its_size(tmp_path):
    path = tmp_path / "m.png"
    cv2.imwrite(str(path), np.where(_disk_image()[1], 255, 0).astype(np.uint8))
    mask = load_mask(path, (120, 160))
    assert mask.dtype == bool and mask.sum() == _disk_image()[1].sum()
    with pytest.raises(ParameterError, match="mask .* is 160x120 but the camera is 80x60"):
        load_mask(path, (60, 80))
    with pytest.raises(ParameterError, match="cannot read mask"):
        load_mask(tmp_path / "none.png")


@pytest.mark.parametrize(
    ("mask", "match"),
    [
        (np.uint8(1), r"mask must be 2-D \[H, W\] = \[120, 160\], got 0-D shape \(\)"),
        ("mask.png", "mask must be an \\[H, W\\] array, got str"),
        (None, "got NoneType"),
        ([1, 0, 1], r"got 1-D shape \(3,\)"),
        (
            np.ones((120, 160, 3), np.uint8),
            "mask has 3 channels; a mask is a single channel .* 160x120",
        ),
        (np.ones((60, 80), bool), "mask is 80x60 but the camera is 160x120"),
        (np.array([["a"] * 160] * 120), "must hold numbers or booleans, got dtype <U1"),
        (np.full((120, 160), np.nan), "non-finite"),
    ],
)
def test_check_mask_gives_a_typed_error_for_every_wrong_mask(mask, match):
    with pytest.raises(ParameterError, match=match):
        check_mask(mask, (120, 160))


def test_check_mask_accepts_any_numeric_2d_mask():
    mask = np.zeros((120, 160), np.float32)
    mask[10:20, 30:40] = 0.5
    got = check_mask(mask[..., None], (120, 160))  # [H, W, 1] is one channel too
    assert got.dtype == bool and got.shape == (120, 160) and got.sum() == 100


def test_a_colour_mask_file_is_read_as_grey(tmp_path):
    path = tmp_path / "c.png"
    colour = np.zeros((120, 160, 3), np.uint8)
    colour[:, :80] = (0, 0, 255)
    cv2.imwrite(str(path), colour)
    assert load_mask(path, (120, 160)).sum() == 120 * 80


def test_a_mask_keeps_detections_off_the_circle_border():
    img, inside = _disk_image(seed=1)
    lens = EquidistantModel.from_fov(200.0, (120, 160), margin_px=-40.0)
    free = SphereFast(lens, threshold=20, device="cpu").detect(img)
    masked = SphereFast(lens, threshold=20, device="cpu", mask=image_circle_mask(img)).detect(img)
    r_free = np.hypot(free.pixels[:, 0] - 80, free.pixels[:, 1] - 60)
    r_masked = np.hypot(masked.pixels[:, 0] - 80, masked.pixels[:, 1] - 60)
    assert (r_free > 47).sum() > 5 and r_masked.max() <= 47


def test_process_with_the_bundled_mask(tmp_path):
    opts = ProcessOptions(input=str(REC / "fisheye_ros2.mcap"), output=str(tmp_path / "o.mcap"),
                          calib={None: str(REC / "fisheye_ros2_calib.txt")}, device="cpu",
                          topics=["/front/image_raw"], mask=str(REC / "fisheye_ros2_mask.png"))  # fmt: skip
    masked = run_process(opts, log=None)
    opts.mask = None
    opts.output = str(tmp_path / "p.mcap")
    free = run_process(opts, log=None)
    assert masked.frames == free.frames == 30
    assert 0 < masked.keypoints < free.keypoints


def test_detect_cli_auto_mask(tmp_path, capsys):
    img, _ = _disk_image(seed=2)
    lens = EquidistantModel.from_fov(200.0, (120, 160), margin_px=-40.0)
    image, calib = tmp_path / "f.png", tmp_path / "cam.json"
    cv2.imwrite(str(image), img)
    calib.write_text(__import__("json").dumps(lens.params()))
    assert main(["detect", str(image), "--calib", str(calib), "--device", "cpu"]) == 0
    n_free = int(capsys.readouterr().out.split()[0])
    assert (
        main(["detect", str(image), "--calib", str(calib), "--device", "cpu", "--auto-mask"]) == 0
    )
    n_masked = int(capsys.readouterr().out.split()[0])
    assert 0 < n_masked < n_free
