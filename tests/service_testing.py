"""Helpers shared by the service tests (not a conftest: plain functions and classes).

Every Zenoh session here listens or connects on an explicit ``tcp/127.0.0.1:<port>`` with
multicast scouting off, so tests never see each other or the network.
"""

from __future__ import annotations

import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from loopback import (  # noqa: F401  (re-exported for the test modules)
    DEMO_CAMERAS_HW,
    endpoint,
    free_port,
    router_session,
)
from loopback import noise_frame as noise_image  # noqa: F401
from loopback import write_demo_cameras as write_calibrations  # noqa: F401

from spherefast_service.client import DetectorClient
from spherefast_service.config import load_config
from spherefast_service.node import DetectionService, build_detector

SIZE_HW = DEMO_CAMERAS_HW["front"]


def service_config(calibs: dict[str, Path], port: int, **overrides: Any):
    """A CPU config for ``calibs`` listening on ``port``, multicast scouting off; no
    automatic valid region (the tests compare with ``SphereFast(model)`` in process)."""
    base = {
        "zenoh.listen": [endpoint(port)],
        "zenoh.multicast_scouting": False,
        "device": "cpu",
        "detector.auto_mask": False,
    }
    return load_config(
        cameras=[(k, str(v)) for k, v in calibs.items()], overrides={**base, **overrides}
    )


def client(port: int, **kwargs: Any) -> DetectorClient:
    return DetectorClient(endpoint(port), **kwargs)


def assert_same_keypoints(got: Any, want: Any) -> None:
    np.testing.assert_array_equal(got.xy, want.xy)
    np.testing.assert_array_equal(got.bearings, want.bearings)
    np.testing.assert_array_equal(got.scores, want.scores)
    assert got.truncated == want.truncated
    assert tuple(got.image_size_hw) == tuple(want.image_size_hw)


class GatedDetector:
    """Wraps a real detector; ``detect`` reports entry on ``entered`` and waits for ``gate``.

    ``fail_with`` makes the next call raise that exception instead (once).
    """

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.model = inner.model
        self.config = inner.config
        self.settings = inner.settings
        self.gate = threading.Event()
        self.gate.set()
        self.entered: queue.Queue[int] = queue.Queue()
        self.fail_with: BaseException | None = None

    def detect(self, image: np.ndarray, **kwargs: Any) -> Any:
        self.entered.put(1)
        if not self.gate.wait(30):
            raise RuntimeError("test gate never opened")
        if self.fail_with is not None:
            exc, self.fail_with = self.fail_with, None
            raise exc
        return self.inner.detect(image, **kwargs)


class GatedFactory:
    """A detector factory whose detectors are :class:`GatedDetector`, kept by camera id."""

    def __init__(self) -> None:
        self.detectors: dict[str, GatedDetector] = {}

    def __call__(self, cam: Any, device: str | None) -> GatedDetector:
        det = self.detectors[cam.id] = GatedDetector(build_detector(cam, device))
        return det


def wait_for(predicate: Any, timeout: float = 10.0, what: str = "condition") -> Any:
    """Poll ``predicate()`` (a state query, e.g. a service's counters) until truthy."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class ServiceProcess:
    """``spherefast-service ARGS`` in a subprocess, its output pumped into :attr:`lines`
    (None at EOF) and kept in :attr:`output`; a context manager (killed on the way out).

    ``preexec_fn`` runs in the child before exec (e.g. to ignore SIGXFSZ).
    """

    def __init__(self, args: list[str], *, preexec_fn: Callable[[], None] | None = None):
        exe = shutil.which("spherefast-service", path=str(Path(sys.executable).parent))
        command = [exe] if exe else [sys.executable, "-m", "spherefast_service.cli"]
        self.proc = subprocess.Popen(
            [*command, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            preexec_fn=preexec_fn,
        )
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.output.append(line)
            self.lines.put(line)
        self.lines.put(None)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_for_line(self, text: str, timeout: float = 60.0) -> str:
        """The first line (from now on) containing ``text``.

        Raises:
            AssertionError: the process ended, or ``timeout`` passed without one.
        """
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(
                    f"no line with {text!r} after {timeout} s:\n" + "".join(self.output)
                ) from None
            if line is None:
                raise AssertionError(
                    f"exited ({self.proc.wait()}) before a line with "
                    f"{text!r}:\n" + "".join(self.output)
                )
            if text in line:
                return line

    def wait_ready(self, timeout: float = 60.0) -> None:
        self.wait_for_line("ready", timeout)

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
        """A ``/proc/<pid>/status`` memory field in bytes (``VmRSS``, ``VmHWM``: peak)."""
        with open(f"/proc/{self.pid}/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
        raise AssertionError(f"no {field} for process {self.pid}")

    def __enter__(self) -> ServiceProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)


def serve_args(
    calibs: dict[str, Path], port: int, *extra: str, log_level: str = "WARNING"
) -> list[str]:
    """``serve`` on loopback ``port`` with ``calibs``' cameras, CPU, then ``extra``."""
    args = [
        "--log-level",
        log_level,
        "serve",
        "--listen",
        endpoint(port),
        "--multicast-scouting",
        "off",
        "--device",
        "cpu",
    ]
    for cam, path in calibs.items():
        args += ["--camera", f"{cam}={path}"]
    return [*args, *extra]


__all__ = [
    "DetectionService",
    "GatedDetector",
    "GatedFactory",
    "SIZE_HW",
    "ServiceProcess",
    "assert_same_keypoints",
    "client",
    "endpoint",
    "free_port",
    "router_session",
    "service_config",
    "serve_args",
    "noise_image",
    "wait_for",
    "write_calibrations",
]
