"""``process`` output paths: never onto an input, clean errors when the output cannot be
written (full disk, a directory, an unwritable overlay), no partial file left behind.

Issue 17 items 1, 4 and the ``--overlay`` part of 13. Before: ``process rec.mcap.partial
-o rec.mcap`` truncated its own input; a full disk or ``-o`` a directory ended in a
traceback after all the work and left ``.partial`` files; an unwritable ``--overlay``
left a 1-frame output.
"""

from __future__ import annotations

import builtins
import errno
import hashlib
import io
import os
from pathlib import Path

import pytest
from mcap.reader import make_reader
from test_mcap_fixtures import frames, write_calib, write_ros2

from spherefast_service import process as process_mod
from spherefast_service.cli import main
from spherefast_service.process import (
    EXIT_OK,
    EXIT_USAGE,
    ProcessError,
    ProcessOptions,
    run_process,
)

N = 12


@pytest.fixture
def calib(tmp_path: Path) -> Path:
    return write_calib(tmp_path / "calib_results.txt")


@pytest.fixture
def src(tmp_path: Path) -> Path:
    return write_ros2(tmp_path / "in.mcap", frames(N), chunk_size=4096)


def _opts(src: Path, out: Path, calib: Path, **kw) -> ProcessOptions:
    return ProcessOptions(
        input=str(src), output=str(out), calib={None: str(calib)}, device="cpu", **kw
    )


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _keypoint_frames(path: Path) -> int:
    with open(path, "rb") as fh:
        return sum(ch.topic.endswith("/keypoints") for _, ch, _ in make_reader(fh).iter_messages())


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".partial"))


# Item 1: the temporary output is never an input --------------------------------------


def test_input_named_like_the_temporary_output_is_left_intact(tmp_path, src, calib):
    partial = tmp_path / "rec.mcap.partial"
    os.replace(src, partial)
    before = _digest(partial)
    out = tmp_path / "rec.mcap"
    summary = run_process(_opts(partial, out, calib), log=None)
    assert summary.exit_code == EXIT_OK and summary.frames == N
    assert _digest(partial) == before  # the input: byte for byte as it was
    assert _keypoint_frames(out) == N
    assert _leftovers(tmp_path) == ["rec.mcap.partial"]


@pytest.mark.parametrize("how", ["same path", "hard link", "symlink", "relative path"])
def test_output_that_is_the_input_under_another_name_is_refused(
    tmp_path, src, calib, monkeypatch, how
):
    before = _digest(src)
    if how == "same path":
        out = src
    elif how == "hard link":
        out = tmp_path / "link.mcap"
        os.link(src, out)
    elif how == "symlink":
        out = tmp_path / "sym.mcap"
        out.symlink_to(src)
    else:
        monkeypatch.chdir(tmp_path)
        out = Path("sub/../in.mcap")
        (tmp_path / "sub").mkdir()
    with pytest.raises(ProcessError, match=r"-o .* is the input \("):
        run_process(_opts(src, out, calib), log=None)
    assert _digest(src) == before and _leftovers(tmp_path) == []


@pytest.mark.parametrize(
    ("flags", "match"),
    [
        (lambda t, c: {"output": c}, r"-o .* is the calibration"),
        (lambda t, c: {"mask": str(t / "o.mcap")}, r"-o .* is the mask"),
        (lambda t, c: {"overlay": str(t / "in.mcap")}, r"--overlay .* is the input"),
        (lambda t, c: {"overlay": str(c)}, r"--overlay .* is the calibration"),
        (lambda t, c: {"overlay": str(t / "o.mcap")}, r"--overlay .* is the -o file"),
    ],
    ids=["output=calib", "output=mask", "overlay=input", "overlay=calib", "overlay=output"],
)
def test_no_output_may_be_another_given_path(tmp_path, src, calib, flags, match):
    (tmp_path / "o.mcap").write_bytes(b"old")
    given = flags(tmp_path, calib)
    out = Path(given.pop("output", tmp_path / "o.mcap"))
    before = {p.name: _digest(p) for p in tmp_path.iterdir()}
    with pytest.raises(ProcessError, match=match):
        run_process(_opts(src, out, calib, **given), log=None)
    assert {p.name: _digest(p) for p in tmp_path.iterdir()} == before


# Item 4: output errors are one clean message, exit 2, nothing left --------------------


def test_output_that_is_a_directory_is_refused_before_any_work(tmp_path, src, calib, capsys):
    out = tmp_path / "out.mcap"
    out.mkdir()
    with pytest.raises(ProcessError, match="is a directory"):
        run_process(_opts(src, out, calib), log=None)
    assert process_main_exit(src, out, calib) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is a directory; give a file name" in err
    assert list(out.iterdir()) == [] and _leftovers(tmp_path) == []


def process_main_exit(src: Path, out: Path, calib: Path, *extra: str) -> int:
    return main(
        [
            "process",
            str(src),
            "-o",
            str(out),
            "--calib",
            str(calib),
            "--device",
            "cpu",
            "--quiet",
            *extra,
        ]
    )


class _FullDiskFile(io.FileIO):
    """A file on a disk with ``budget`` bytes free: writes past it fail with ENOSPC,
    the last one partially, as a real full disk does."""

    budget = 0

    def write(self, b) -> int:  # type: ignore[override]
        left = type(self).budget
        if left <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = super().write(bytes(b)[:left])
        type(self).budget -= n
        return n


@pytest.fixture
def full_disk(monkeypatch):
    """Files opened for writing under a ``.partial`` name get :class:`_FullDiskFile`."""
    real_open = builtins.open

    def fake_open(file, mode="r", *args, **kwargs):
        if "w" in mode and "b" in mode and str(file).endswith(".partial"):
            return io.BufferedWriter(_FullDiskFile(file, "w"))
        return real_open(file, mode, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake_open)
    return _FullDiskFile


@pytest.mark.parametrize("budget", [0, 300, 6_000, 14_000])  # output: ~16.7 KB
def test_full_disk_is_a_clean_error_and_removes_the_partial_output(
    tmp_path, src, calib, full_disk, capsys, budget
):
    full_disk.budget = budget
    before = _digest(src)
    out = tmp_path / "out.mcap"
    with pytest.raises(
        ProcessError,
        match=r"No space left on device \(errno 28\); nothing "
        r"was written \(the partial output .* removed\)",
    ):
        run_process(_opts(src, out, calib), log=None)
    assert not out.exists() and _leftovers(tmp_path) == []
    full_disk.budget = budget
    assert process_main_exit(src, out, calib) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith("spherefast-service process: error: ")
    assert err.count("\n") == 1 and "Traceback" not in err
    assert _digest(src) == before and not out.exists() and _leftovers(tmp_path) == []


def test_without_a_full_disk_the_same_run_succeeds(tmp_path, src, calib, full_disk):
    full_disk.budget = 10 << 20
    out = tmp_path / "out.mcap"
    assert run_process(_opts(src, out, calib), log=None).exit_code == EXIT_OK
    assert _keypoint_frames(out) == N and _leftovers(tmp_path) == []


# Item 13: the overlay --------------------------------------------------------------


@pytest.mark.parametrize(
    ("overlay", "match"),
    [
        ("missing/first.png", "folder .* does not exist"),
        ("first.xyz", "OpenCV cannot write that image format"),
        ("adir", "is a directory"),
    ],
)
def test_unwritable_overlay_is_refused_before_any_work(tmp_path, src, calib, overlay, match):
    (tmp_path / "adir").mkdir()
    out = tmp_path / "out.mcap"
    with pytest.raises(ProcessError, match=match):
        run_process(_opts(src, out, calib, overlay=str(tmp_path / overlay)), log=None)
    assert not out.exists() and _leftovers(tmp_path) == []


def test_overlay_failing_mid_run_leaves_no_one_frame_output(tmp_path, src, calib, monkeypatch):
    monkeypatch.setattr(process_mod.cv2, "imwrite", lambda path, img: False)
    out = tmp_path / "out.mcap"
    with pytest.raises(
        ProcessError, match="cannot write the overlay image .*first.png; nothing was written"
    ):
        run_process(_opts(src, out, calib, overlay=str(tmp_path / "first.png")), log=None)
    assert not out.exists() and _leftovers(tmp_path) == []
