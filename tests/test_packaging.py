"""The distribution ships exactly our two import names, with every subpackage and data file."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]
FOLDERS = {"spherefast_warp": REPO / "spherefast_warp", "spherefast_service": REPO / "service"}


def _config() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_subpackage_is_listed():
    listed = set(_config()["packages"])
    found = set()
    for name, folder in FOLDERS.items():
        for init in folder.rglob("__init__.py"):
            rel = init.parent.relative_to(folder).parts
            found.add(".".join((name, *rel)))
    assert found == listed, (
        f"pyproject.toml packages differ: missing {found - listed}, extra {listed - found}"
    )


def test_the_wheel_ships_only_our_top_level_names(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(REPO)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = tmp_path.glob("spherefast-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    assert top == {"spherefast_warp", "spherefast_service"}
    assert "spherefast_warp/py.typed" in names and "spherefast_service/py.typed" in names
    assert any(n.endswith("Keypoints.msg") for n in names), "the ROS message definitions ship"
    assert not any(n.startswith("service/") for n in names)
