"""Choosing and checking the Warp device (never changing a process-wide default)."""

from __future__ import annotations

import os
import sys
import tempfile
import threading
import warnings
from typing import Any

import warp as wp

from .errors import DeviceError

_initialised = False
_load_lock = threading.Lock()
_loaded: set[tuple[int, str]] = set()


#: Set to 1 to see Warp's own start-up output (the CUDA-driver notice on CPU machines).
VERBOSE_ENV = "SPHEREFAST_VERBOSE"
#: Warp's native notice on a machine without an NVIDIA driver: expected, not news.
_NO_DRIVER = b"Could not find or load the NVIDIA CUDA driver"


def init_warp(verbose: bool | None = None) -> None:
    """Initialise Warp once, quietly.

    Warp's INFO lines (banner, per-module compile times) would drown our CLI output, and
    its native library prints a warning straight to stderr on every start of a machine
    without an NVIDIA driver, where the CPU is the expected device. Unless ``verbose``
    (or ``SPHEREFAST_VERBOSE=1``), that one line is dropped; anything else Warp prints
    at start is passed on. A user who already chose a log level keeps it.
    """
    global _initialised
    if _initialised:
        return
    if verbose is None:
        verbose = os.environ.get(VERBOSE_ENV, "").strip() not in ("", "0")
    if wp.config.log_level == wp.LOG_INFO:
        wp.config.log_level = wp.LOG_WARNING
    level = wp.config.log_level
    wp.config.log_level = max(level, wp.LOG_ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if verbose:
                wp.init()
            else:
                _without_driver_notice(wp.init)
    finally:
        wp.config.log_level = level
    _initialised = True


def _without_driver_notice(fn: Any) -> None:
    """Run ``fn`` with file descriptor 2 captured; re-emit all but the driver notice."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable stderr: nothing to filter
        fn()
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            fn()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            lines = [ln for ln in tmp.read().splitlines(True) if _NO_DRIVER not in ln]
            if lines:
                os.write(2, b"".join(lines))


def ensure_loaded(kernel: wp.Kernel, device: str) -> None:
    """Compile/load a kernel's module once, before threads race to launch it."""
    key = (id(kernel), device)
    if key in _loaded:
        return
    with _load_lock:
        if key not in _loaded:
            wp.load_module(kernel.module, device=device)
            _loaded.add(key)


def resolve_device(device: str | None) -> str:
    """``None`` -> ``"cuda:0"`` when a CUDA device exists, else ``"cpu"``.

    Raises:
        DeviceError: the named device does not exist.
    """
    init_warp()
    if device is None:
        return "cuda:0" if wp.is_cuda_available() else "cpu"
    if not isinstance(device, str):
        raise DeviceError(f"device must be a string like 'cpu' or 'cuda:0', got {device!r}")
    name = "cuda:0" if device == "cuda" else device
    if name.startswith("cuda") and not wp.is_cuda_available():
        raise DeviceError(f"device {device!r} requested but no CUDA device is available")
    try:
        return str(wp.get_device(name))
    except (RuntimeError, ValueError) as exc:
        raise DeviceError(f"unknown Warp device {device!r}: {exc}") from exc
