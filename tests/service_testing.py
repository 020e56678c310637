"""Helpers shared by the service tests (not a conftest: plain functions and classes).

Every Zenoh session here listens or connects on an explicit ``tcp/127.0.0.1:<port>`` with
multicast scouting off, so tests never see each other or the network.
"""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from loopback import (  # noqa: F401  (re-exported for the test modules)
    DEMO_CAMERAS_HW,
    ServiceProcess,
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
