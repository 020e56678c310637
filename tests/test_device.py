"""Warp start-up is quiet on CPU machines unless asked, and devices resolve as documented."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import warp as wp

from spherefast_warp.device import init_warp, resolve_device
from spherefast_warp.errors import DeviceError

_INIT = "from spherefast_warp.device import init_warp; init_warp(); print('ready')"


def _start(env_extra: dict[str, str]) -> subprocess.CompletedProcess:
    env = {**os.environ, **env_extra}
    return subprocess.run(
        [sys.executable, "-c", _INIT], capture_output=True, text=True, env=env, timeout=120
    )


def test_no_driver_notice_unless_verbose():
    quiet = _start({"SPHEREFAST_VERBOSE": "0"})
    assert quiet.returncode == 0 and quiet.stdout.strip() == "ready"
    assert "CUDA driver" not in quiet.stderr
    init_warp()
    if wp.is_cuda_available():
        pytest.skip("this machine has a CUDA driver: Warp prints no notice to filter")
    loud = _start({"SPHEREFAST_VERBOSE": "1"})
    assert "Could not find or load the NVIDIA CUDA driver" in loud.stderr


def test_unknown_devices_are_typed_errors():
    with pytest.raises(DeviceError, match="'tpu:0'"):
        resolve_device("tpu:0")
    with pytest.raises(DeviceError, match="must be a string"):
        resolve_device(0)  # type: ignore[arg-type]
    assert resolve_device("cpu") == "cpu"
