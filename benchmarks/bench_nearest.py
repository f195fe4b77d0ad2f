"""Exact nearest-point queries: Warp hash grid (CPU, CUDA) against scipy's cKDTree.

    python benchmarks/bench_nearest.py [--n 150000] [--frames 40] [--span S]

The build is the index's construction and the coarser grids its queries need (made when a round first needs one).
Queries: the deformed reference of every frame (N x T points, a few mm off the surface, some far outliers, given in
no particular order) against that frame's scan (N points), all frames in one grouped launch, on the device already
as in tracking; the targets are uploaded in the build. cKDTree builds one tree per frame.
"""
import argparse
import os
import sys
import time

import numpy as np
import warp as wp
from scipy.spatial import cKDTree

sys.path.insert(0, os.path.dirname(__file__))
from _common import devices, face_like, print_measurement, timeit  # noqa: E402
from floors import describe, rates  # noqa: E402

from warpface.nearest import PointIndex  # noqa: E402


def parser():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=150_000)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--cpu-frames", type=int, default=4)
    ap.add_argument("--devices", nargs="+", default=None, help="default: the CPU and every GPU")
    ap.add_argument("--span", type=float, default=None,
                    help="a round at radius r searches cells at least r / SPAN wide (default: the index's own choice)")
    return ap


def measure(a):
    """(title, rows, columns) of this benchmark for parsed arguments ``a``."""
    rng = np.random.default_rng(0)
    rows = []
    for dev in (getattr(a, "devices", None) or devices()):
        T = a.frames if dev != "cpu" else min(a.cpu_frames, a.frames)
        scans = [face_like(a.n, rng) for _ in range(T)]
        q = np.concatenate([face_like(a.n, rng) + rng.normal(scale=0.2, size=(a.n, 3)).astype(np.float32) for _ in range(T)])
        q[:: 5000] += np.float32(30.0)
        g = np.repeat(np.arange(T, dtype=np.int32), a.n)
        wp.load_module("warpface.kernels.nearest", device=dev)
        # as tracking has them: the scans concatenated once on the host, the queries made on the device
        targets = np.concatenate(scans)
        offsets = np.arange(T + 1, dtype=np.int64) * a.n
        qd, gd = wp.array(q, dtype=wp.vec3, device=dev), wp.array(g, dtype=wp.int32, device=dev)
        # the targets' upload alone (host memory to the device), a part of the build that depends on the host
        t_up = timeit(lambda: wp.array(targets, dtype=wp.vec3, device=dev), dev, repeat=3)
        t0 = time.perf_counter()
        idx = PointIndex(targets, device=dev, group_offsets=offsets)
        if getattr(a, "span", None):
            idx.span = a.span
        wp.synchronize_device(dev)
        t_build = time.perf_counter() - t0
        # the coarser grids are built when a round first needs one: the first query's time beyond a later one's
        # counts as building
        t0 = time.perf_counter()
        idx.nearest(qd, gd)
        wp.synchronize_device(dev)
        t_first = time.perf_counter() - t0
        t_q = timeit(lambda: idx.nearest(qd, gd), dev, repeat=3, warmup=0)
        t_build += max(t_first - t_q, 0.0)
        d, _ = idx.nearest(qd, gd)
        d = d.numpy()
        t0 = time.perf_counter()
        trees = [cKDTree(scans[t]) for t in range(T)]
        ref = np.concatenate([trees[t].query(q[t * a.n:(t + 1) * a.n])[0] for t in range(T)])
        t_kd = time.perf_counter() - t0
        # floors: an exact search must at least compare every target as near as twice the answer (a grid's cells
        # resolve no finer), counted on a sample; queries read, answers written, targets read once. The build:
        # points read, a cell key and an index written, and a 4-pass radix sort of both
        smp = rng.choice(a.n, 2000, replace=False)
        near = np.mean([len(x) for x in trees[0].query_ball_point(q[smp], np.maximum(2.0 * ref[smp], 1e-6))])
        r = rates(dev)
        f_q = r.seconds(dists=len(q) * near, nbytes=len(q) * 20 + 12 * a.n * T)
        f_b = r.seconds(nbytes=a.n * T * (12 + 8 + 4 * 16))
        rows.append(dict(device=dev, frames=T, span=idx.span, levels=len({k for k, _ in idx._search}),
                         build_ms=f"{t_build * 1e3:.0f}", upload_ms=f"{t_up * 1e3:.0f}", build_floor_ms=f"{f_b * 1e3:.3g}",
                         query_ms=f"{t_q * 1e3:.1f}", query_floor_ms=f"{f_q * 1e3:.3g}",
                         query_x_floor=f"{t_q / f_q:.1f}", per_frame_ms=f"{t_q / T * 1e3:.2f}",
                         build_query_per_frame_ms=f"{(t_build + t_q) / T * 1e3:.2f}",
                         ckdtree_ms=f"{t_kd * 1e3:.0f}", speedup_vs_ckdtree=f"{t_kd / t_q:.1f}x",
                         max_abs_err=f"{np.abs(d - ref).max():.1e}", rates=describe(r)))
    return (f"nearest point, N={a.n} queries and targets per frame (cKDTree: build + query, one core); query floor: "
            f"the targets within twice each answer's distance ({near:.1f} a query here)", rows,
            ["device", "frames", "span", "levels", "build_ms", "upload_ms", "build_floor_ms", "query_ms", "query_floor_ms", "query_x_floor",
             "per_frame_ms", "build_query_per_frame_ms", "ckdtree_ms", "speedup_vs_ckdtree", "max_abs_err", "rates"])


if __name__ == "__main__":
    print_measurement(measure, parser)
