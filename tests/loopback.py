"""The loopback rig: free ports, endpoints, a router-mode session, two demo cameras and
seeded noise frames.

Used by the service tests, the load test and the scale-out benchmark (``benchmarks/``
puts this folder on ``sys.path``), which all run Zenoh peers on explicit 127.0.0.1
endpoints with multicast scouting off. Not part of the installed packages. The noise
frames are ``spherefast-service bench``'s own (:func:`spherefast_service.bench.noise_frame`).
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import zenoh

from spherefast_service.bench import noise_frame
from spherefast_warp import EquidistantModel, OCamModel

__all__ = [
    "DEMO_CAMERAS_HW",
    "endpoint",
    "free_port",
    "noise_frame",
    "router_session",
    "write_demo_cameras",
]

#: The demo cameras' image sizes (height, width): an OCamCalib "front", an equidistant "rear".
DEMO_CAMERAS_HW = {"front": (240, 320), "rear": (256, 288)}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    """The Zenoh TCP endpoint of ``port`` on 127.0.0.1."""
    return f"tcp/127.0.0.1:{port}"


def router_session(port: int) -> zenoh.Session:
    """A router-mode Zenoh session listening on loopback (zenohd is not needed)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint(port)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def write_demo_cameras(folder: Path) -> dict[str, Path]:
    """Calibrations of :data:`DEMO_CAMERAS_HW`'s cameras written into ``folder``.

    ``front``: an OCamCalib ``calib_results.txt`` (320x240); ``rear``: an equidistant
    180-degree lens as params JSON (288x256).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ocam = OCamModel(
        pol=[-200.0, 0, 1e-3],
        center_rc=(119.5, 159.5),
        affine=(1.0, 0.0, 0.0),
        size_hw=DEMO_CAMERAS_HW["front"],
    )
    equi = EquidistantModel.from_fov(180.0, size_hw=DEMO_CAMERAS_HW["rear"])
    (folder / "front.txt").write_text(ocam.to_text())
    (folder / "rear.json").write_text(json.dumps(equi.params()))
    return {"front": folder / "front.txt", "rear": folder / "rear.json"}
