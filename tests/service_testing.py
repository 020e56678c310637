"""Helpers shared by the service tests (not a conftest: plain functions and classes).

Every Zenoh session here listens or connects on an explicit ``tcp/127.0.0.1:<port>`` with
multicast scouting off, so tests never see each other or the network.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.client import DetectorClient
from service.config import load_config
from service.loopback import endpoint, free_port, router_session  # noqa: F401
from service.node import DetectionService, build_detector
from spherefast_warp import EquidistantModel, OCamModel

SIZE_HW = (240, 320)


def write_calibrations(folder: Path) -> dict[str, Path]:
    """Two small cameras: an OCamCalib file (320x240) and an equidistant JSON (288x256)."""
    ocam = OCamModel(
        pol=[-200.0, 0, 1e-3], center_rc=(119.5, 159.5), affine=(1.0, 0.0, 0.0), size_hw=SIZE_HW
    )
    equi = EquidistantModel.from_fov(180.0, size_hw=(256, 288))
    (folder / "front.txt").write_text(ocam.to_text())
    (folder / "rear.json").write_text(json.dumps(equi.params()))
    return {"front": folder / "front.txt", "rear": folder / "rear.json"}


def noise_image(size_hw: tuple[int, int], seed: int) -> np.ndarray:
    """Seeded blurred noise: hundreds of corners."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, size_hw).astype(np.float32), (0, 0), 1.5)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def service_config(calibs: dict[str, Path], port: int, **overrides: Any):
    """A CPU config for ``calibs`` listening on ``port``, multicast scouting off."""
    base = {"zenoh.listen": [endpoint(port)], "zenoh.multicast_scouting": False, "device": "cpu"}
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


__all__ = [
    "DetectionService",
    "GatedDetector",
    "GatedFactory",
    "SIZE_HW",
    "assert_same_keypoints",
    "client",
    "endpoint",
    "free_port",
    "router_session",
    "service_config",
    "noise_image",
    "wait_for",
    "write_calibrations",
]
