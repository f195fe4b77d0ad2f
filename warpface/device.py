"""Device selection: CUDA when present, the CPU otherwise."""
from __future__ import annotations

import os

import warp as wp

from .errors import WarpfaceError

__all__ = ["resolve_device", "host_threads", "run_split", "peak_device_bytes"]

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


def peak_device_bytes(device: str) -> int | None:
    """High-water mark of Warp's CUDA memory pool on ``device``, in bytes, since the process started (None on the
    CPU, or where the pool is off and nothing is tracked).
    """
    if not str(device).startswith("cuda"):
        return None
    try:
        if not wp.is_mempool_enabled(device):
            return None
        return int(wp.get_mempool_used_mem_high(device))
    except Exception:   # older Warp without the query: report nothing rather than fail a finished run
        return None


_POOL = None


def host_threads(device: str) -> int:
    """Worker threads for CPU launches: Warp runs a CPU kernel on one core, and releases the GIL while it runs, so
    independent slices of one launch can run on every core. 1 on CUDA. ``WARPFACE_CPU_THREADS`` overrides.
    """
    if not str(device).startswith("cpu"):
        return 1
    env = os.environ.get("WARPFACE_CPU_THREADS")
    if env:
        return max(1, int(env))
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:
        n = os.cpu_count() or 1
    return max(1, min(n, 8))


def run_split(device: str, n: int, fn, *, min_chunk: int = 2048, module=None) -> None:
    """Call fn(a, b) over contiguous slices [a, b) of range(n), in parallel threads on the CPU.

    module: the Python module of the kernels fn launches, loaded first so no two threads compile it at once.
    """
    global _POOL
    k = host_threads(device)
    if k <= 1 or n < 2 * min_chunk:
        fn(0, n)
        return
    if module is not None:
        wp.load_module(module, device=device)
    k = min(k, max(1, n // min_chunk))
    edges = [round(i * n / k) for i in range(k + 1)]
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor
        _POOL = ThreadPoolExecutor(max_workers=host_threads(device), thread_name_prefix="warpface-cpu")
    for f in [_POOL.submit(fn, a, b) for a, b in zip(edges[:-1], edges[1:])]:
        f.result()
