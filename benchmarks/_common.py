"""Shared helpers of the benchmarks: timing with device sync, and table printing."""
import time

import numpy as np
import warp as wp


def timeit(fn, device, repeat=5, warmup=1):
    """Median seconds of fn() over ``repeat`` runs, synchronising ``device`` around each."""
    for _ in range(warmup):
        fn()
    wp.synchronize_device(device)
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def devices():
    wp.config.quiet = True
    wp.config.log_level = 30
    wp.init()
    return ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


def table(rows, cols):
    w = [max(len(c), *(len(str(r.get(c, ""))) for r in rows)) for c in cols]
    print("  ".join(c.ljust(x) for c, x in zip(cols, w)))
    for r in rows:
        print("  ".join(str(r.get(c, "")).ljust(x) for c, x in zip(cols, w)))


def face_like(n, rng):
    """n points on a face-sized curved sheet (cm)."""
    u = rng.uniform(-1, 1, (n, 2))
    return np.c_[8 * u[:, 0], 10 * u[:, 1], 5 * (1 - 0.4 * u[:, 0] ** 2 - 0.25 * u[:, 1] ** 2)
                 + 2 * np.exp(-(u[:, 0] ** 2 + u[:, 1] ** 2) / 0.05)].astype(np.float32)
