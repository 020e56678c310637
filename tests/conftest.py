"""Shared fixtures: Warp devices, the shared third-party datasets, small synthetic lenses."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from spherefast_warp.device import init_warp
from spherefast_warp.evaluation.datasets import shared_datasets_dir

REPO = Path(__file__).resolve().parents[1]
#: The real third-party data sets by the library's rule (``$SPHEREFAST_DATASETS``, else
#: ``../shared/datasets`` beside the repository); None when absent.
SHARED = shared_datasets_dir()


def _devices() -> list[str]:
    import warp as wp

    init_warp()
    return ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


@pytest.fixture(scope="session", autouse=True)
def hermetic_lut_cache(tmp_path_factory) -> Iterator[Path]:
    """Point the LUT cache at a temporary folder for the whole run, never ~/.cache.

    An environment variable, so that subprocesses (the service, the CLI) inherit it.
    """
    folder = tmp_path_factory.mktemp("lut-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SPHEREFAST_CACHE_DIR", str(folder))
        yield folder


@pytest.fixture(params=_devices())
def device(request) -> str:
    """Every Warp device present: ``cpu`` always, ``cuda:0`` where there is one."""
    return request.param


@pytest.fixture
def router() -> Iterator[int]:
    """A Zenoh router on a free 127.0.0.1 port for the test (multicast scouting off);
    yields the port."""
    from loopback import free_port, router_session

    port = free_port()
    session = router_session(port)
    yield port
    session.close()


@pytest.fixture(scope="session")
def shared_datasets() -> Path:
    """The shared data sets (``$SPHEREFAST_DATASETS`` or ``../shared/datasets``); tests
    that need them skip when they are absent."""
    if SHARED is None:
        pytest.skip(
            "real third-party data not found: set SPHEREFAST_DATASETS or put them in "
            "../shared/datasets (only in the dev sandbox)"
        )
    return SHARED


def real_calibration_files() -> list[Path]:
    """Every OCamCalib ``calib_results*.txt`` of the shared data sets (empty if absent)."""
    if SHARED is None:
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


def assert_same_detections(a, b) -> None:
    """Two detections are bit-identical: counts, pixels, scores, positions and bearings."""
    assert (a.total, a.truncated) == (b.total, b.truncated)
    np.testing.assert_array_equal(a.pixels, b.pixels)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.xy, b.xy)
    np.testing.assert_array_equal(a.bearings, b.bearings)
