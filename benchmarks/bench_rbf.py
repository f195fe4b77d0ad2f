"""Dense RBF deformation: Warp (CPU, CUDA) against scipy's RBFInterpolator, N points x M centres x T frames.

    python benchmarks/bench_rbf.py [--n 150000] [--frames 40] [--centres 68 200 500]

Both directions: forward D(F^0 -> F^t) (shared centres, one launch for all frames) and inverse D(F^t -> F^0)
(new centres every frame). scipy is timed on one frame and scaled by T. Checks Warp against scipy first.
"""
import argparse
import os
import sys
import time

import numpy as np
from scipy.interpolate import RBFInterpolator

sys.path.insert(0, os.path.dirname(__file__))
from _common import devices, face_like, print_measurement, timeit  # noqa: E402
from floors import describe, rates  # noqa: E402

from warpface.rbf import deform, deform_framed, fit_rbf  # noqa: E402
from warpface.settings import RBFSettings  # noqa: E402


def parser():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=150_000)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--centres", type=int, nargs="+", default=[68, 200, 500])
    ap.add_argument("--cpu-frames", type=int, default=4, help="frames timed on the CPU backend (scaled to --frames)")
    ap.add_argument("--devices", nargs="+", default=None, help="default: the CPU and every GPU")
    return ap


def measure(a):
    """(title, rows, columns) of this benchmark for parsed arguments ``a``."""
    rng = np.random.default_rng(0)
    X = face_like(a.n, rng)
    rows = []
    s = RBFSettings(kernel="linear", affine=True, smoothing=0.0)
    for M in a.centres:
        K0 = X[rng.choice(a.n, M, replace=False)].astype(np.float64)
        Kt = K0[None] + rng.normal(scale=0.2, size=(a.frames, M, 3))
        fit_rbf(K0, Kt, np.ones((a.frames, M), bool), s, mm_per_unit=10.0)          # compile and warm up
        t0 = time.perf_counter()
        sp = RBFInterpolator(K0, Kt[0] - K0, kernel="linear", degree=1)
        ref = X + sp(X)
        t_scipy = (time.perf_counter() - t0) * a.frames
        for dev in (getattr(a, "devices", None) or devices()):
            T = a.frames if dev != "cpu" else min(a.cpu_frames, a.frames)
            sub = fit_rbf(K0, Kt[:T], np.ones((T, M), bool), s, mm_per_unit=10.0)
            got = deform(X, sub, device=dev).numpy()[0]
            rel = float(np.abs(got - ref).max() / np.abs(ref).max())
            import warp as wp
            Xd = wp.array(X, dtype=wp.vec3, device=dev)
            out = wp.empty((T, a.n), dtype=wp.vec3, device=dev)
            t_fwd = timeit(lambda: deform(Xd, sub, device=dev, out=out), dev, repeat=3 if dev == "cpu" else 10) * a.frames / T
            inv = fit_rbf(Kt[:T], np.broadcast_to(K0, (T, M, 3)), np.ones((T, M), bool), s, mm_per_unit=10.0)
            pf = wp.array(np.repeat(np.arange(T, dtype=np.int32), a.n), dtype=wp.int32, device=dev)
            Pd = wp.array(np.tile(X, (T, 1)), dtype=wp.vec3, device=dev)
            t_inv = timeit(lambda: deform_framed(Pd, pf, inv, device=dev), dev, repeat=3 if dev == "cpu" else 10) * a.frames / T
            pairs = a.n * M * a.frames
            # forward: the kernel matrix once (N x M values), then a product with T frames' coefficients (N x M x T
            # 3-vector multiply-adds), T frames of points written; inverse: N x M x T kernel values, each with its
            # multiply-add, T frames of points read and written. A linear kernel value costs a distance evaluation
            r = rates(dev)
            f_fwd = r.seconds(dists=a.n * M, madds=pairs, nbytes=12 * a.n * (a.frames + 1))
            f_inv = r.seconds(dists=pairs, madds=pairs, nbytes=24 * a.n * a.frames)
            rows.append(dict(M=M, device=dev, fwd_ms=f"{t_fwd * 1e3:.2f}", fwd_floor_ms=f"{f_fwd * 1e3:.3g}",
                             fwd_x_floor=f"{t_fwd / f_fwd:.1f}", inv_ms=f"{t_inv * 1e3:.2f}",
                             inv_floor_ms=f"{f_inv * 1e3:.3g}", inv_x_floor=f"{t_inv / f_inv:.1f}",
                             scipy_ms=f"{t_scipy * 1e3:.0f}", speedup_vs_scipy=f"{t_scipy / t_fwd:.0f}x",
                             max_rel_err=f"{rel:.1e}", rates=describe(r)))
    return (f"RBF deformation, N={a.n}, T={a.frames} (linear kernel + affine; scipy timed on 1 frame x T); floors: "
            "forward N x M kernel values + N x M x T multiply-adds, inverse N x M x T of both", rows,
            ["M", "device", "fwd_ms", "fwd_floor_ms", "fwd_x_floor", "inv_ms", "inv_floor_ms", "inv_x_floor",
             "scipy_ms", "speedup_vs_scipy", "max_rel_err", "rates"])


if __name__ == "__main__":
    print_measurement(measure, parser)
