"""The LUT disk cache: round trip, damaged entries, durable writes, the size cap, the CLI.

The damage tests use only the public ``build_lut`` and the files it leaves, so they run
against any version of the cache (they fail on one where a damaged entry breaks the build).
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from spherefast_warp import EquidistantModel, ParameterError, build_lut
from spherefast_warp.ring import DEFAULT_MAX_MB, cache_clear, cache_dir, cache_info
from spherefast_warp.ring.cache_cli import format_size

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lens() -> EquidistantModel:
    return EquidistantModel.from_fov(190.0, size_hw=(60, 80), margin_px=2.0)


@pytest.fixture(scope="module")
def fresh(lens) -> dict:
    """Uncached builds to compare against, by ring settings."""
    return {
        ("linear", "auto"): build_lut(lens, ring="linear", cache=False),
        ("constant", "radial"): build_lut(lens, ring="constant", layout="radial", cache=False),
    }


def assert_same_lut(got, want) -> None:
    assert (got.ring, got.rc, got.k, got.size_hw, got.layout) == (
        want.ring,
        want.rc,
        want.k,
        want.size_hw,
        want.layout,
    )
    assert got.max_error_px == want.max_error_px
    np.testing.assert_array_equal(got.packed, want.packed)
    np.testing.assert_array_equal(got.mask, want.mask)
    assert got.packed.dtype == want.packed.dtype and got.mask.dtype == want.mask.dtype
    assert (got.radial is None) == (want.radial is None)
    if want.radial is not None:
        np.testing.assert_array_equal(got.radial.table, want.radial.table)
        np.testing.assert_array_equal(got.radial.b, want.radial.b)
        assert got.radial.handedness == want.radial.handedness


def only_entry(folder: Path) -> Path:
    entries = list(folder.glob("*.npz"))
    assert len(entries) == 1, entries
    return entries[0]


def test_round_trip_and_location(lens, fresh, tmp_path, monkeypatch):
    built = build_lut(lens, ring="linear", cache=str(tmp_path))
    assert built.build_s > 0 and len(list(tmp_path.glob("*.npz"))) == 1
    again = build_lut(lens, ring="linear", cache=str(tmp_path))
    assert again.build_s == 0.0
    assert_same_lut(again, fresh["linear", "auto"])
    other = build_lut(lens, ring="linear", k=0.01, cache=str(tmp_path))
    assert other.build_s > 0 and len(list(tmp_path.glob("*.npz"))) == 2
    monkeypatch.setenv("SPHEREFAST_CACHE_DIR", "off")
    assert cache_dir(None) is None
    monkeypatch.setenv("SPHEREFAST_CACHE_DIR", str(tmp_path / "x"))
    assert cache_dir(None) == tmp_path / "x"


def test_radial_table_round_trips(lens, fresh, tmp_path):
    build_lut(lens, ring="constant", layout="radial", cache=str(tmp_path))
    again = build_lut(lens, ring="constant", layout="radial", cache=str(tmp_path))
    assert again.build_s == 0.0
    assert_same_lut(again, fresh["constant", "radial"])


def test_the_suite_never_writes_the_users_cache(hermetic_lut_cache):
    assert cache_dir(None) == hermetic_lut_cache
    assert os.environ["SPHEREFAST_CACHE_DIR"] == str(hermetic_lut_cache)


# Damaged entries: a miss, rebuilt and replaced ---------------------------------------


def _flip_bit(data: bytes, pos: int) -> bytes:
    out = bytearray(data)
    out[pos] ^= 1 << (pos % 8)
    return bytes(out)


DAMAGE = {
    "zero-length": lambda good: b"",
    "garbage": lambda good: np.random.default_rng(1).bytes(len(good)),
    "truncated-half": lambda good: good[: len(good) // 2],
    "truncated-tail": lambda good: good[:-10],
    "not-a-zip": lambda good: b"PK\x03\x04" + b"\0" * 100,
    "bit-flip-data": lambda good: _flip_bit(good, len(good) // 2),
    "bit-flip-header": lambda good: _flip_bit(good, 40),
    "bit-flip-directory": lambda good: _flip_bit(good, len(good) - 60),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
@pytest.mark.parametrize("settings", [("linear", "auto"), ("constant", "radial")])
def test_a_damaged_entry_is_rebuilt_and_replaced(damage, settings, lens, fresh, tmp_path):
    ring, layout = settings
    build_lut(lens, ring=ring, layout=layout, cache=str(tmp_path))
    path = only_entry(tmp_path)
    good = path.read_bytes()
    path.write_bytes(DAMAGE[damage](good))
    got = build_lut(lens, ring=ring, layout=layout, cache=str(tmp_path))
    assert_same_lut(got, fresh[settings])
    # the entry was replaced by a whole one: the next build is a hit, and equal again
    assert only_entry(tmp_path) == path
    hit = build_lut(lens, ring=ring, layout=layout, cache=str(tmp_path))
    assert hit.build_s == 0.0
    assert_same_lut(hit, fresh[settings])


def test_bit_flips_anywhere_never_give_a_wrong_table(lens, fresh, tmp_path):
    """A flip the zip CRC cannot see (a timestamp) may still hit; nothing else may."""
    build_lut(lens, ring="linear", cache=str(tmp_path))
    path = only_entry(tmp_path)
    good = path.read_bytes()
    rng = np.random.default_rng(7)
    rebuilt = 0
    for pos in sorted(rng.choice(len(good), size=40, replace=False)):
        path.write_bytes(_flip_bit(good, int(pos)))
        got = build_lut(lens, ring="linear", cache=str(tmp_path))
        assert_same_lut(got, fresh["linear", "auto"])
        rebuilt += got.build_s > 0
        path.write_bytes(good)
    assert rebuilt >= 30  # most of the file is CRC-checked payload


def test_an_entry_under_another_key_is_a_miss(lens, fresh, tmp_path):
    build_lut(lens, ring="linear", k=0.01, cache=str(tmp_path))
    wrong = only_entry(tmp_path)
    build_lut(lens, ring="linear", cache=str(tmp_path))
    (right,) = set(tmp_path.glob("*.npz")) - {wrong}
    right.write_bytes(wrong.read_bytes())  # e.g. a file copied over by hand
    got = build_lut(lens, ring="linear", cache=str(tmp_path))
    assert got.build_s > 0
    assert_same_lut(got, fresh["linear", "auto"])


# Writes: atomic, durable, and harmless when the disk says no ---------------------------


def test_a_store_fsyncs_the_file_then_renames_then_fsyncs_the_folder(lens, tmp_path, monkeypatch):
    events: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append("fsync dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "fsync file")
        real_fsync(fd)

    def replace(src, dst):
        events.append("replace")
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    build_lut(lens, ring="linear", cache=str(tmp_path))
    assert events == ["fsync file", "replace", "fsync dir"]
    assert [p.suffix for p in tmp_path.iterdir()] == [".npz"]


def test_a_failed_write_leaves_no_temporary_file(lens, fresh, tmp_path, monkeypatch):
    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", full_disk)
    got = build_lut(lens, ring="linear", cache=str(tmp_path))
    assert_same_lut(got, fresh["linear", "auto"])
    assert list(tmp_path.iterdir()) == []


# The size cap and LRU eviction ---------------------------------------------------------


def test_default_cap_and_a_bad_cap(tmp_path, monkeypatch):
    monkeypatch.delenv("SPHEREFAST_CACHE_MAX_MB", raising=False)
    assert cache_info(tmp_path).cap_bytes == DEFAULT_MAX_MB * 1_000_000 == 512_000_000
    monkeypatch.setenv("SPHEREFAST_CACHE_MAX_MB", "2.5")
    assert cache_info(tmp_path).cap_bytes == 2_500_000
    for bad in ("lots", "-1", "nan", "inf"):
        monkeypatch.setenv("SPHEREFAST_CACHE_MAX_MB", bad)
        with pytest.raises(ParameterError, match=f"SPHEREFAST_CACHE_MAX_MB must be .* got '{bad}'"):
            cache_info(tmp_path)


def test_least_recently_used_entries_are_evicted(lens, tmp_path, monkeypatch):
    build_lut(lens, ring="linear", k=0.001, cache=str(tmp_path))
    a = only_entry(tmp_path)
    size_mb = a.stat().st_size / 1e6
    monkeypatch.setenv("SPHEREFAST_CACHE_MAX_MB", str(2.5 * size_mb))  # room for two
    build_lut(lens, ring="linear", k=0.002, cache=str(tmp_path))
    (b,) = set(tmp_path.glob("*.npz")) - {a}
    now = time.time()
    os.utime(a, (now - 100, now - 100))
    os.utime(b, (now - 50, now - 50))
    assert build_lut(lens, ring="linear", k=0.001, cache=str(tmp_path)).build_s == 0.0  # touches a
    assert a.stat().st_mtime > now - 10
    build_lut(lens, ring="linear", k=0.003, cache=str(tmp_path))  # same size as a and b
    left = set(tmp_path.glob("*.npz"))
    assert len(left) == 2 and a in left and b not in left
    info = cache_info(tmp_path)
    assert info.entries == 2 and info.bytes == sum(p.stat().st_size for p in left)
    assert info.bytes <= info.cap_bytes


def test_a_table_larger_than_the_cap_is_not_stored(lens, tmp_path, monkeypatch):
    monkeypatch.setenv("SPHEREFAST_CACHE_MAX_MB", "0.001")
    lut = build_lut(lens, ring="linear", cache=str(tmp_path))
    assert lut.build_s > 0 and list(tmp_path.glob("*.npz")) == []


def test_stale_temporary_files_are_swept(lens, tmp_path):
    stale, live = tmp_path / ".spherefast-dead.tmp", tmp_path / ".spherefast-busy.tmp"
    stale.write_bytes(b"x")
    live.write_bytes(b"y")
    old = time.time() - 7200
    os.utime(stale, (old, old))
    build_lut(lens, ring="linear", cache=str(tmp_path))
    assert not stale.exists() and live.exists()


def test_info_and_clear_touch_only_entries(lens, tmp_path, monkeypatch):
    monkeypatch.setenv("SPHEREFAST_CACHE_MAX_MB", "3")
    build_lut(lens, ring="linear", cache=str(tmp_path))
    build_lut(lens, ring="shape", cache=str(tmp_path))
    mine = [tmp_path / "notes.txt", tmp_path / "results.npz"]  # a shared folder's own files
    for p in mine:
        p.write_bytes(b"keep me")
    entries = sorted(tmp_path.glob("[0-9a-f]*.npz"))
    info = cache_info(tmp_path)
    assert (info.folder, info.entries, info.cap_bytes) == (tmp_path, 2, 3_000_000)
    assert info.bytes == sum(p.stat().st_size for p in entries)
    removed = cache_clear(tmp_path)
    assert (removed.folder, removed.entries, removed.bytes) == (tmp_path, 2, info.bytes)
    assert sorted(tmp_path.iterdir()) == sorted(mine)
    assert cache_info(tmp_path).entries == 0


def test_info_and_clear_of_a_disabled_or_missing_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SPHEREFAST_CACHE_DIR", "off")
    assert (cache_info().folder, cache_info().entries) == (None, 0)
    assert cache_clear().entries == 0
    missing = tmp_path / "never-created"
    assert cache_info(missing).entries == 0 and cache_clear(missing).bytes == 0
    assert not missing.exists()


# spherefast cache info | clear --------------------------------------------------------


@pytest.mark.parametrize(
    ("n_bytes", "text"),
    [
        (0, "0 B"),
        (999, "999 B"),
        (1000, "1.0 kB"),
        (12_345_678, "12.3 MB"),
        (999_960, "1.0 MB"),
        (5_000_000_000, "5.0 GB"),
    ],
)
def test_sizes_are_printed_for_people(n_bytes, text):
    assert format_size(n_bytes) == text


def _cli(*args: str, env_dir: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "SPHEREFAST_CACHE_DIR": str(env_dir), "SPHEREFAST_CACHE_MAX_MB": "100"}
    return subprocess.run(
        [sys.executable, "-m", "spherefast_warp.cli", "cache", *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=120,
    )


def test_cache_info_and_clear_commands(lens, tmp_path):
    build_lut(lens, ring="linear", cache=str(tmp_path))
    size = format_size(only_entry(tmp_path).stat().st_size)
    info = _cli("info", env_dir=tmp_path)
    assert info.returncode == 0, info.stderr
    assert info.stdout.splitlines() == [
        f"LUT cache: {tmp_path}",
        "entries:   1",
        f"size:      {size} of 100.0 MB (cap: SPHEREFAST_CACHE_MAX_MB)",
    ]
    assert size.endswith(" kB")
    cleared = _cli("clear", env_dir=tmp_path)
    assert cleared.returncode == 0, cleared.stderr
    assert cleared.stdout.strip() == f"removed 1 entry ({size}) from {tmp_path}"
    assert list(tmp_path.glob("*.npz")) == []
    again = _cli("info", env_dir=tmp_path)
    assert "entries:   0" in again.stdout


def test_cache_command_reports_a_bad_cap(tmp_path):
    env = {**os.environ, "SPHEREFAST_CACHE_DIR": str(tmp_path), "SPHEREFAST_CACHE_MAX_MB": "big"}
    res = subprocess.run(
        [sys.executable, "-m", "spherefast_warp.cli", "cache", "info"],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=120,
    )
    assert res.returncode == 2
    assert "SPHEREFAST_CACHE_MAX_MB must be a number of MB >= 0, got 'big'" in res.stderr
