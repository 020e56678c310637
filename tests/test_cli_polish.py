"""Command-line polish: ``--version`` on both commands, ``spherefast bench``'s progress,
``--quick`` and numbers for people."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

import spherefast_warp
from spherefast_warp import bench

BIN = Path(sys.executable).parent
VERSION = importlib.metadata.version("spherefast")


def _run(*cmd: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)


@pytest.mark.parametrize("command", ["spherefast", "spherefast-service"])
def test_version_comes_from_the_installed_distribution(command):
    done = _run(str(BIN / command), "--version")
    assert done.returncode == 0, done.stderr
    assert done.stdout == f"{command} {VERSION}\n"
    assert spherefast_warp.__version__ == VERSION


def _parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    return bench.sweep(parser.parse_args(list(argv)))


def test_quick_fills_the_sweep_and_given_flags_beat_it():
    quick = _parse("--quick")
    assert (quick.sizes, quick.rings, quick.arcs, quick.repeat, quick.real) == (
        ["640x480"],
        ["auto"],
        [9, 12],
        10,
        False,
    )
    full = _parse()
    assert (full.sizes, full.rings, full.arcs, full.repeat, full.real) == (
        ["640x480", "1440x1440", "2048x2048"],
        ["auto", "circle", "constant"],
        [9, 12],
        50,
        True,
    )
    mixed = _parse("--quick", "--repeat", "3", "--sizes", "320x240", "--real")
    assert (mixed.sizes, mixed.rings, mixed.repeat, mixed.real) == (["320x240"], ["auto"], 3, True)


@pytest.mark.parametrize(
    ("value", "digits", "text"),
    [
        (3.61865234375, 2, "3.6"),
        (3.61865234375, 3, "3.62"),
        (0.000177, 2, "1.8e-04"),
        (12.0, 2, "12"),
        (0.823, 3, "0.823"),
        (17.619, 3, "17.6"),
        (23.41, 3, "23.4"),
        (48213.7, 4, "48214"),
        (0.0, 3, "0"),
        (None, 3, "n/a"),
        (float("nan"), 3, "n/a"),
    ],
)
def test_numbers_for_people(value, digits, text):
    assert bench._num(value, digits) == text


def test_bench_quick_reports_progress_and_readable_numbers(tmp_path):
    out = tmp_path / "b.json"
    done = _run(
        str(BIN / "spherefast"),
        "bench",
        "--device",
        "cpu",
        "--quick",
        "--sizes",
        "320x240",
        "--repeat",
        "3",
        "--scene-dir",
        str(tmp_path),
        "--json",
        str(out),
    )
    assert done.returncode == 0, done.stderr
    progress = [ln for ln in done.stderr.splitlines() if ln.startswith("[")]
    assert [ln.split("]")[0] for ln in progress] == ["[1 of 2", "[2 of 2"]
    assert "320x240 room" in progress[0] and "ring auto, n=9" in progress[0]
    assert "ring auto, n=12" in progress[1]
    assert re.search(r"^bench: 2 rows in \d+:\d\d$", done.stderr, re.M)
    # the table: at most 3 significant digits a number, the load to 2 (no "3.61865234375")
    header = next(ln for ln in done.stdout.splitlines() if ln.startswith("spherefast bench"))
    assert re.search(r"load (\d\.\d|\d+|0\.\d\d?|n/a)\)", header), header
    table = [ln for ln in done.stdout.splitlines() if ln.startswith("| 320x240")]
    assert len(table) == 2
    cells = [c.strip() for ln in table for c in ln.strip("|").split("|")]
    decimals = [c for c in cells if re.fullmatch(r"\d*\.\d+", c)]
    assert decimals and all(len(c.replace(".", "").lstrip("0")) <= 3 for c in decimals), table
    assert table[1].split("|")[6].strip() == "8.3e-04"  # circle ring: 64 B over 76800 px
    assert table[1].split("|")[7].strip() == "64 B"
    rows = json.loads(out.read_text())["rows"]
    assert [(r["ring"], r["n"]) for r in rows] == [("auto=shape", 9), ("auto=circle", 12)]
    assert rows[1]["lut_bytes_per_px"] == pytest.approx(64 / (320 * 240))  # JSON keeps all digits


def test_bench_help_states_defaults_and_the_quick_run():
    done = _run(str(BIN / "spherefast"), "bench", "--help")
    assert done.returncode == 0, done.stderr
    text = " ".join(done.stdout.split())
    assert "--quick" in text and "[default: 50; --quick: 10]" in text
    assert "[default: auto circle constant; --quick: auto]" in text
    assert re.search(
        r"full CPU sweep takes about [\d ]+(to \d+ )?minutes and --quick about \d+ s", text
    )
