"""Shared fixtures: Warp devices, the shared third-party datasets, small synthetic lenses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from spherefast_warp.device import init_warp

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "datasets"


def _devices() -> list[str]:
    import warp as wp

    init_warp()
    return ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


@pytest.fixture(params=_devices())
def device(request) -> str:
    """Every Warp device present: ``cpu`` always, ``cuda:0`` where there is one."""
    return request.param


@pytest.fixture(scope="session")
def shared_datasets() -> Path:
    """``../shared/datasets`` beside the repo; tests that need it skip when it is absent."""
    if not SHARED.is_dir():
        pytest.skip(f"real third-party data not found at {SHARED} (only in the dev sandbox)")
    return SHARED


def real_calibration_files() -> list[Path]:
    """Every OCamCalib ``calib_results*.txt`` under ../shared/datasets (empty if absent)."""
    if not SHARED.is_dir():
        return []
    files = sorted(SHARED.glob("*/calib_results*.txt")) + sorted(SHARED.glob("calib-files/*.txt"))
    return files


def smooth_noise(shape: tuple[int, int], seed: int, blur: float = 1.5) -> np.ndarray:
    """Seeded blurred noise with strong contrast: many corners of every kind."""
    import cv2

    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, size=shape).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), blur)
    img = (img - img.min()) / max(float(np.ptp(img)), 1e-6) * 255
    return np.rint(img).astype(np.uint8)
