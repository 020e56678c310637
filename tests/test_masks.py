"""Detection masks: loading, checking, the automatic valid region in use, and the CLIs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from spherefast_service.process import ProcessOptions, run_process
from spherefast_warp import EquidistantModel, ParameterError, SphereFast
from spherefast_warp.cli import main
from spherefast_warp.masks import check_mask, load_mask
from spherefast_warp.valid_region import valid_region

REC = __import__("pathlib").Path(__file__).resolve().parents[1] / "recordings"


def _disk_image(h=120, w=160, r=50, seed=0):
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    inside = np.hypot(yy - 60, xx - 80) <= r
    img[inside] = rng.integers(30, 250, size=int(inside.sum()))
    img[55:65, 75:85] = 0  # a dark object inside the circle stays inside the mask
    return img, inside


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


def test_the_automatic_mask_keeps_detections_off_the_circle_border():
    img, inside = _disk_image(seed=1)
    lens = EquidistantModel.from_fov(200.0, (120, 160), margin_px=5.0)
    det = SphereFast(lens, threshold=20, device="cpu")
    region = valid_region(lens, img)
    assert region.source == "frames" and region.inner is None
    assert region.mask[60, 80]  # the dark object at the centre is scene, not a blind spot
    free = det.detect(img)
    masked = det.detect(img, mask=region.mask)
    r_free = np.hypot(free.pixels[:, 0] - 80, free.pixels[:, 1] - 60)
    r_masked = np.hypot(masked.pixels[:, 0] - 80, masked.pixels[:, 1] - 60)
    assert (r_free > 47).sum() > 5
    assert r_masked.max() <= 50 - region.shrink_px + 1
    # inside the shrunk circle nothing is lost
    keep = r_free <= 50 - region.shrink_px - 1
    assert {tuple(p) for p in free.pixels[keep]} <= {tuple(p) for p in masked.pixels}


def test_process_with_the_bundled_mask(tmp_path):
    opts = ProcessOptions(
        input=str(REC / "fisheye_ros2.mcap"),
        output=str(tmp_path / "o.mcap"),
        calib={None: str(REC / "fisheye_ros2_calib.txt")},
        device="cpu",
        topics=["/front/image_raw"],
        mask=str(REC / "fisheye_ros2_mask.png"),
    )
    masked = run_process(opts, log=None)
    opts.mask = None
    opts.auto_mask = False  # the whole calibrated frame
    opts.output = str(tmp_path / "p.mcap")
    free = run_process(opts, log=None)
    assert masked.frames == free.frames == 30
    assert 0 < masked.keypoints < free.keypoints


def test_detect_cli_auto_mask(tmp_path, capsys):
    img, _ = _disk_image(seed=2)
    lens = EquidistantModel.from_fov(200.0, (120, 160), margin_px=5.0)
    image, calib = tmp_path / "f.png", tmp_path / "cam.json"
    cv2.imwrite(str(image), img)
    calib.write_text(__import__("json").dumps(lens.params()))
    base = ["detect", str(image), "--calib", str(calib), "--device", "cpu"]
    assert main(base) == 0
    n_free = int(capsys.readouterr().out.split()[0])
    png = tmp_path / "mask.png"
    assert (
        main([*base, "--auto-mask", "--write-mask", str(png), "--json", str(tmp_path / "k.json")])
        == 0
    )
    out = capsys.readouterr().out
    n_masked = int(out.split()[0])
    assert 0 < n_masked < n_free
    assert "mask: frames, image circle (80." in out and ") r 50.0 px" in out
    written = load_mask(png, (120, 160))
    yy, xx = np.mgrid[0:120, 0:160]
    assert written[60, 80] and not written[np.hypot(yy - 60, xx - 80) > 47].any()
    saved = __import__("json").loads((tmp_path / "k.json").read_text())
    assert saved["mask"]["source"] == "frames" and abs(saved["mask"]["radius_px"] - 50) < 1


def test_detect_cli_writes_the_user_mask_it_used(tmp_path, capsys):
    img, inside = _disk_image(seed=3)
    lens = EquidistantModel.from_fov(200.0, (120, 160), margin_px=5.0)
    image, calib, user = tmp_path / "f.png", tmp_path / "cam.json", tmp_path / "u.png"
    cv2.imwrite(str(image), img)
    cv2.imwrite(str(user), np.where(inside, 255, 0).astype(np.uint8))
    calib.write_text(__import__("json").dumps(lens.params()))
    png = tmp_path / "used.png"
    args = ["detect", str(image), "--calib", str(calib), "--device", "cpu", "--mask", str(user)]
    assert main([*args, "--write-mask", str(png)]) == 0
    assert "mask: user" in capsys.readouterr().out
    written = load_mask(png, (120, 160))
    assert not written[~inside].any() and written.sum() > 0.8 * inside.sum()
    with pytest.raises(SystemExit):
        main([*args, "--auto-mask"])  # one or the other
