"""Choosing and checking the Warp device (never changing a process-wide default)."""

from __future__ import annotations

import threading
import warnings

import warp as wp

from .errors import DeviceError

_initialised = False
_load_lock = threading.Lock()
_loaded: set[tuple[int, str]] = set()


def init_warp() -> None:
    """Initialise Warp once, quietly."""
    global _initialised
    if not _initialised:
        # Warp's INFO lines (banner, per-module compile times) would drown our CLI output;
        # a user who already chose a log level keeps it. The missing-driver warning on a
        # CPU-only machine is expected, so init itself runs at ERROR level.
        if wp.config.log_level == wp.LOG_INFO:
            wp.config.log_level = wp.LOG_WARNING
        level = wp.config.log_level
        wp.config.log_level = max(level, wp.LOG_ERROR)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            wp.init()
        wp.config.log_level = level
        _initialised = True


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
