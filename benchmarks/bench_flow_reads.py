"""The colour flow's reads (kernels.flow.colour_at) timed on each grid level: which cell size suits a read.

    python benchmarks/bench_flow_reads.py [CAPTURE.usdc] [--points 150000] [--frames 40] [--device cuda:0]

CAPTURE defaults to the textured procedural sample (usd_samples/make_sample.py --texture, made once in the temp
folder). Every frame's reference points are read at their own positions (as the flow's steps do), on the grid
the reads use (the narrowest cells at least as wide as a read's reach) and on the grids with cells half and
twice as wide; prints each one's time (the median of three launches after one to compile) beside the reads'
largest difference from the first grid's.
"""
import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)
from _common import sample_arguments, sample_capture, table  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sample_arguments(ap)
    a = ap.parse_args()
    import warp as wp

    from warpface.nearest import FrameIndex, spatial_order
    from warpface.settings import ColourFlowSettings
    from warpface.surface_flow import READ_REACH, _Reader, read_scales
    from warpface.usd import read_capture
    path = sample_capture(a.capture, a.points, a.frames, texture=True)
    cap = read_capture(path)
    scans = FrameIndex(cap.scans, device=a.device, colours=cap.colours)
    T = cap.frames
    ref = np.asarray(cap.scans[cap.reference], np.float32)
    V = len(ref)
    blur, _ = read_scales(ColourFlowSettings(), scans, cap.mm_per_unit)
    reader = _Reader(scans, blur)
    idx = scans.index(0)
    # each frame's reads at the reference points moved by nothing: the same count and spread as a flow step's
    q = wp.array(np.tile(ref, (T, 1)), dtype=wp.vec3, device=a.device)
    groups = wp.array(np.repeat(np.arange(T, dtype=np.int32), V), dtype=wp.int32, device=a.device)
    order = wp.array(spatial_order(ref, scans.cell, frames=T), dtype=wp.int32, device=a.device)
    today = idx.grid_at_least(reader.radius)
    base = next(k for k, (c, g) in idx._levels.items() if g is today)
    rows, first = [], None
    for k in sorted({max(base - 1, 0), base, base + 1}, key=lambda k: (k != base, k)):
        cell, grid = idx._level(k)
        idx.grid_at_least = lambda width, grid=grid: grid
        times = []
        for i in range(4):
            wp.synchronize_device(a.device)
            t0 = time.perf_counter()
            out = reader.read(0, T, q, groups, order)
            wp.synchronize_device(a.device)
            times.append(time.perf_counter() - t0)
        value = out[0].numpy()
        first = value if first is None else first
        rows.append(dict(cell_mm=f"{cell * cap.mm_per_unit:.2f}", radius_mm=f"{reader.radius * cap.mm_per_unit:.2f}",
                         reads=T * V, ms=f"{1e3 * np.median(times[1:]):.1f}",
                         max_difference=f"{np.abs(value - first).max():.2e}"))
    print(f"{path}: {V} points x {T} frames on {a.device}, reads reaching {READ_REACH} blurs")
    table(rows, list(rows[0].keys()))


if __name__ == "__main__":
    main()
