"""Device selection: CUDA when present, the CPU otherwise."""
from __future__ import annotations

import os

import numpy as np
import warp as wp

from .errors import WarpfaceError

__all__ = ["resolve_device", "host_threads", "run_split", "peak_device_bytes", "copy_to_host", "gpu_lanes"]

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


def gpu_lanes(device: str, lanes: int) -> int:
    """Threads a kernel splits one item's loop over: ``lanes`` on a GPU, where one thread an item leaves it idle,
    and 1 on a CPU, where the lanes would only repeat the work on the same cores.
    """
    return int(lanes) if wp.get_device(device).is_cuda else 1


_STAGES: dict = {}


def copy_to_host(src: wp.array, out: np.ndarray) -> np.ndarray:
    """Copy a Warp array into the host array ``out`` (the same number of bytes, e.g. (T, n, 3) float32 for a vec3
    array of T * n), and return ``out``.

    From a GPU, through a page-locked staging buffer kept per device and dtype: a copy to freshly allocated
    pageable memory (``wp.array.numpy()``) runs at a fraction of the bus's rate, and a tracking iteration copies
    every point of every frame back.
    """
    if not out.flags.c_contiguous:
        raise ValueError("copy_to_host needs a C-contiguous host array")
    if src.ndim > 1:
        src = src.flatten()
    flat = out.reshape(-1).view(np.uint8)
    if flat.nbytes != src.shape[0] * wp.types.type_size_in_bytes(src.dtype):
        raise ValueError(f"copy_to_host: {src.shape[0]} elements of {src.dtype.__name__} into {out.nbytes} bytes")
    if not src.device.is_cuda:
        flat[:] = src.numpy().reshape(-1).view(np.uint8)
        return out
    n = src.shape[0]
    key = (str(src.device), src.dtype)
    stage = _STAGES.get(key)
    if stage is None or stage.shape[0] < n:
        stage = _STAGES[key] = wp.empty(max(n, 1), dtype=src.dtype, device="cpu", pinned=True)
    wp.copy(stage, src, count=n)
    wp.synchronize_device(src.device)
    flat[:] = stage.numpy()[:n].reshape(-1).view(np.uint8)
    return out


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
