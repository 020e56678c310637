"""The ``spherefast`` command line: detect, demo, eval."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from spherefast_warp.camera import EquidistantModel, OCamModel
from spherefast_warp.cli import main
from spherefast_warp.evaluation.render import render
from spherefast_warp.evaluation.scenes import polygon_planes


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    """A rendered fisheye image and its (OCamCalib) calibration on disk."""
    folder = tmp_path_factory.mktemp("cli")
    eq = EquidistantModel.from_fov(180.0, size_hw=(160, 200))
    # an OCamCalib polynomial fitted to the equidistant lens (a1 = 0 as the toolbox has it)
    rho = np.linspace(1e-3, 120.0, 300)
    z = -rho / np.tan(rho / eq.f)
    basis = np.stack([(rho / 120.0) ** (2 * i) for i in range(6)], axis=1)
    even = np.linalg.lstsq(basis, z, rcond=None)[0] / 120.0 ** (2 * np.arange(6))
    pol = np.zeros(11)
    pol[::2] = even
    cam = OCamModel(pol, (eq.center_xy[1], eq.center_xy[0]), (1.0, 0.0, 0.0), eq.size_hw)
    view = render(cam, polygon_planes(seed=2), supersample=3, noise_sigma=1.0)
    calib = folder / "calib_results.txt"
    calib.write_text(cam.to_text())
    image = folder / "frame.png"
    cv2.imwrite(str(image), view.image)
    return calib, image, view


def test_detect_writes_json_and_overlay(scene_files, tmp_path, capsys):
    calib, image, view = scene_files
    out_png, out_json = tmp_path / "o.png", tmp_path / "k.json"
    rc = main(
        [
            "detect",
            str(image),
            "--calib",
            str(calib),
            "--device",
            "cpu",
            "-o",
            str(out_png),
            "--json",
            str(out_json),
            "--compare",
        ]
    )
    assert rc == 0
    data = json.loads(out_json.read_text())
    xy = np.array(data["xy"])
    assert len(xy) > 5 and data["settings"]["device"] == "cpu"
    # most detections are near a true corner of the rendered scene
    truth = view.corners_xy[view.corners_visible]
    d = np.linalg.norm(xy[:, None] - truth[None], axis=2).min(axis=1)
    assert np.mean(d < 3.0) > 0.5
    overlay = cv2.imread(str(out_png))
    assert overlay.shape[0] == 160 and overlay.shape[1] > 400  # side by side
    assert "OpenCV FAST:" in capsys.readouterr().out


def test_detect_reports_bad_input_without_a_traceback(scene_files, tmp_path, capsys):
    calib, image, _ = scene_files
    assert main(["detect", str(tmp_path / "none.png"), "--calib", str(calib)]) == 2
    assert "cannot read image" in capsys.readouterr().err
    wrong = tmp_path / "small.png"
    cv2.imwrite(str(wrong), np.zeros((50, 60), np.uint8))
    assert main(["detect", str(wrong), "--calib", str(calib), "--device", "cpu"]) == 2
    assert "image is 60x50 but the detector was built for 200x160" in capsys.readouterr().err
    assert main(["detect", str(image), "--calib", str(tmp_path / "nope.txt")]) == 2
    with pytest.raises(SystemExit) as bad_flag:  # argparse, with the option table's check
        main(["detect", str(image), "--calib", str(calib), "--threshold", "0"])
    assert bad_flag.value.code == 2
    assert "threshold must be in 1..254, got 0" in capsys.readouterr().err


def test_demo_writes_a_side_by_side_png(tmp_path, capsys):
    out = tmp_path / "demo.png"
    assert main(["demo", "-o", str(out), "--size", "200", "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "planar FAST" in text and "true corners within 3 px" in text
    img = cv2.imread(str(out))
    assert img.shape[1] >= 400 and img.shape[0] > 200  # side by side, with the rim zoom below


def test_eval_quick_subset_writes_tables_and_targets(tmp_path, capsys):
    out = tmp_path / "eval"
    rc = main(
        [
            "eval",
            "--quick",
            "--no-real",
            "--lenses",
            "ideal-190",
            "--size",
            "200",
            "--scenes",
            "polygons",
            "--n",
            "9",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    md = (out / "results.md").read_text()
    assert "## Targets: default vs planar FAST" in md and "| ideal-190 | synthetic | 9 |" in md
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    dets = {r["detector"] for r in rows}
    assert {"opencv", "constant", "default"} <= dets
    outer = [r for r in rows if r["band"] == "outer" and r["budget"] == "all"]
    assert all(0.0 <= float(r["recall3"]) <= 1.0 for r in outer)
    assert any(p.name.startswith("bands_") for p in out.iterdir())


def test_detect_default_ring_follows_the_arc_length(scene_files, tmp_path):
    calib, image, _ = scene_files
    for n, ring, rc in ((9, "shape", 3.0), (12, "circle", 3.75)):
        out = tmp_path / f"k{n}.json"
        assert (
            main(
                [
                    "detect",
                    str(image),
                    "--calib",
                    str(calib),
                    "--device",
                    "cpu",
                    "--n",
                    str(n),
                    "--ring",
                    "auto",
                    "--json",
                    str(out),
                ]
            )
            == 0
        )
        settings = json.loads(out.read_text())["settings"]
        assert (settings["ring"], settings["rc"], settings["merge"]) == (ring, rc, 1.3)


def test_one_subcommand_table_pattern_for_both_command_lines(capsys):
    import argparse

    from spherefast_service.cli import COMMANDS as SERVICE_COMMANDS
    from spherefast_warp.cli import COMMANDS
    from spherefast_warp.subcommands import Subcommand, parse_args

    assert {"detect", "demo", "eval", "bench"} <= set(COMMANDS)
    assert set(SERVICE_COMMANDS) == {"serve", "bench", "process", "replay"}
    for cmd in (*COMMANDS.values(), *SERVICE_COMMANDS.values()):
        assert isinstance(cmd, Subcommand) and cmd.available()
        assert callable(cmd.function(cmd.add)) and callable(cmd.function(cmd.run))
    # a module that is not installed hides its command; only the chosen one gets flags
    table = {
        "here": Subcommand("present", "spherefast_warp.bench"),
        "gone": Subcommand("absent", "spherefast_warp.no_such_module"),
    }
    args = parse_args(argparse.ArgumentParser(prog="x"), table, ["here", "--repeat", "3"])
    assert (args.command, args.repeat) == ("here", 3)
    with pytest.raises(SystemExit):
        parse_args(argparse.ArgumentParser(prog="x"), table, ["gone"])
    assert "invalid choice: 'gone'" in capsys.readouterr().err


def test_help_of_every_detector_command_shows_the_option_defaults(capsys):
    from spherefast_service.cli import main as service_main

    for argv, prog in (
        (["detect", "--help"], main),
        (["demo", "--help"], main),
        (["bench", "--help"], main),
        (["serve", "--help"], service_main),
        (["process", "--help"], service_main),
    ):
        with pytest.raises(SystemExit):
            prog(argv)
        text = " ".join(capsys.readouterr().out.split())
        for flag in (
            "--threshold THRESHOLD FAST intensity threshold t [default: 20]",
            "--max-keypoints",
            "--no-nonmax",
            "--apex-shift",
            "--layout",
        ):
            assert flag in text, (argv, flag)
