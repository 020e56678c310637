"""The loopback rig: free ports, endpoints, a router-mode session, two demo cameras,
seeded noise frames and a ``spherefast-service`` subprocess.

Used by the service tests, the load test and the scale-out benchmark (``benchmarks/``
puts this folder on ``sys.path``), which all run Zenoh peers on explicit 127.0.0.1
endpoints with multicast scouting off. Not part of the installed packages. The noise
frames are ``spherefast-service bench``'s own (:func:`spherefast_service.bench.noise_frame`).
"""

from __future__ import annotations

import json
import queue
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import zenoh
from procs import PumpedProcess

from spherefast_service.bench import noise_frame
from spherefast_warp import EquidistantModel, OCamModel

__all__ = [
    "DEMO_CAMERAS_HW",
    "ServiceProcess",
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


class ServiceProcess(PumpedProcess):
    """``spherefast-service ARGS`` in a subprocess, its output pumped into :attr:`lines`
    (None at EOF, so the pipe never fills) and kept in :attr:`output`; a context manager
    (killed on the way out if still running: :meth:`stop` for a clean exit).

    ``env`` replaces the environment; ``preexec_fn`` runs in the child before exec (e.g.
    to ignore SIGXFSZ).
    """

    def __init__(
        self,
        args: list[str],
        *,
        env: dict[str, str] | None = None,
        preexec_fn: Callable[[], None] | None = None,
    ) -> None:
        exe = shutil.which("spherefast-service", path=str(Path(sys.executable).parent))
        command = [exe] if exe else [sys.executable, "-m", "spherefast_service.cli"]
        self.args = args
        super().__init__([*command, *args], name="service", env=env, preexec_fn=preexec_fn)

    def wait_for_line(self, text: str, timeout: float = 60.0, *, exact: bool = False) -> str:
        """The first line (from now on) containing ``text`` (``exact``: equal to it).

        Raises:
            RuntimeError: the process ended, or ``timeout`` passed without one.
        """
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise RuntimeError(
                    f"no line with {text!r} after {timeout} s:\n" + "".join(self.output)
                ) from None
            if line is None:
                raise RuntimeError(
                    f"exited ({self.proc.wait()}) before a line with "
                    f"{text!r}:\n" + "".join(self.output)
                )
            if (line.strip() == text) if exact else (text in line):
                return line

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Block until the service prints its ``ready`` line."""
        self.wait_for_line("ready", timeout, exact=True)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 30.0) -> int:
        """Send ``sig``, wait for the exit status (SIGKILL if it does not come), drain."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        code = self.proc.wait(timeout)
        while self.lines.get(timeout=10) is not None:
            pass
        return code

    def status(self, field: str) -> int:
        """A ``/proc/<pid>/status`` memory field in bytes (``VmRSS``; ``VmHWM``: peak)."""
        with open(f"/proc/{self.pid}/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
        raise RuntimeError(f"no {field} for process {self.pid}")

    def __enter__(self) -> ServiceProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)
