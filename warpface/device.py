"""Device selection: CUDA when present, the CPU otherwise."""
from __future__ import annotations

import os

import warp as wp

from .errors import WarpfaceError

__all__ = ["resolve_device"]

_initialised = False


def _init():
    global _initialised
    if not _initialised:
        if not os.environ.get("WARPFACE_VERBOSE"):
            wp.config.quiet = True
            wp.config.log_level = 30   # warp.LOG_WARNING
        wp.init()
        _initialised = True


def resolve_device(device: str | None = None) -> str:
    """Return a Warp device name for ``device`` ('cpu', 'cuda', 'cuda:N' or None for the best available)."""
    _init()
    if device is None or device == "auto":
        device = os.environ.get("WARPFACE_DEVICE") or ("cuda:0" if wp.is_cuda_available() else "cpu")
    if device == "cuda":
        device = "cuda:0"
    if device.startswith("cuda"):
        if not wp.is_cuda_available():
            raise WarpfaceError(f"device {device!r} requested, but no CUDA GPU was found; use --device cpu")
        try:
            wp.get_device(device)
        except Exception:
            raise WarpfaceError(
                f"device {device!r} requested, but only {wp.get_cuda_device_count()} CUDA device(s) exist"
            ) from None
    elif device != "cpu":
        raise WarpfaceError(f"unknown device {device!r}: expected cpu, cuda or cuda:N")
    return device
