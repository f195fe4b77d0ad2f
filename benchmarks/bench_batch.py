"""Throughput of `warpface batch` and of windowed long captures on Ray, against one GPU (or one worker) measured
in the same run.

    python benchmarks/bench_batch.py --gpus 1 2 4 [--captures 8 --points 150000 --frames 40]
                                     [--long-frames 400 --window 50]
    python benchmarks/bench_batch.py --device cpu --gpus 1 2 --captures 4 --points 20000 --frames 10   # CPU workers

Captures come from the sample's procedural face (usd_samples/make_sample.py), written once to --workdir. For each
count in --gpus a local Ray instance with that many GPUs (CPU workers with --device cpu) tracks all of them
through `warpface.batch.track_many`; the table gives the wall time, captures per hour, the speed-up against the
first count, and the median task time (so the overhead of Ray's start, the object transfers and the file reads is
the wall time less the tasks' share). Then one long capture in windows on the first and last counts, with the seam
figures (stitched frame-to-frame motion against the largest inside the windows; at most 1.1 is seamless).
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "usd_samples"))
from _common import table  # noqa: E402

import warpface  # noqa: E402
from warpface.batch import BatchRow, seam_motion, track_many, track_windows  # noqa: E402


def _captures(a):
    import make_sample
    os.makedirs(a.workdir, exist_ok=True)
    paths = []
    for i in range(a.captures):
        p = os.path.join(a.workdir, f"cap{i}_{a.points}x{a.frames}.usdc")
        if not os.path.exists(p):
            make_sample.write_capture(p, frames=a.frames, points=a.points, seed=100 + i)
        paths.append(p)
    long = os.path.join(a.workdir, f"long_{a.points}x{a.long_frames}.usdc")
    if a.long_frames and not os.path.exists(long):
        make_sample.write_capture(long, frames=a.long_frames, points=a.points, seed=99)
    return paths, long


def _ray(count, device):
    import ray
    if ray.is_initialized():
        ray.shutdown()
    if device == "cpu":
        ray.init(num_cpus=count, num_gpus=0, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(num_cpus=max(count, 1) * 2, num_gpus=count, include_dashboard=False, log_to_driver=False)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--gpus", type=int, nargs="+", default=[1, 2, 4], help="GPU counts (CPU workers with --device cpu)")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--captures", type=int, default=8)
    ap.add_argument("--points", type=int, default=150_000)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--long-frames", type=int, default=400, help="0: no long capture")
    ap.add_argument("--window", type=int, default=50)
    ap.add_argument("--overlap", type=int, default=8)
    ap.add_argument("--workdir", default="/tmp/warpface-bench-batch")
    a = ap.parse_args()
    import ray
    paths, long = _captures(a)
    s = warpface.PipelineSettings(track=warpface.TrackSettings(device=a.device))
    rows, base = [], None
    for count in a.gpus:
        _ray(count, a.device)
        out = os.path.join(a.workdir, f"out{count}")
        t0 = time.perf_counter()
        recs = track_many([BatchRow(input=p, output=os.path.basename(p)[:-5]) for p in paths], s, out, force=True)
        wall = time.perf_counter() - t0
        base = base or wall
        secs = [r.seconds for r in recs if r.seconds]
        rows.append(dict(run="batch", workers=count, captures=len(paths), wall_s=f"{wall:.1f}",
                         captures_per_hour=f"{3600 * len(paths) / wall:.0f}", speedup=f"{base / wall:.2f}",
                         task_median_s=f"{np.median(secs):.1f}" if secs else "",
                         failed=sum(r.status == "failed" for r in recs), worst_seam=""))
        print(rows[-1], flush=True)
    if a.long_frames:
        lbase = None
        for count in sorted({a.gpus[0], a.gpus[-1]}):
            _ray(count, a.device)
            t0 = time.perf_counter()
            st, plan, parts = track_windows(long, s, a.window, a.overlap, with_windows=True)
            wall = time.perf_counter() - t0
            lbase = lbase or wall
            seams = seam_motion(plan, parts, st)
            rows.append(dict(run=f"{a.long_frames} frames, --window {a.window}", workers=count, captures=1,
                             wall_s=f"{wall:.1f}", captures_per_hour="", speedup=f"{lbase / wall:.2f}",
                             task_median_s=f"{np.median([p.seconds for p in parts]):.1f}",
                             failed="", worst_seam=f"{max(x['ratio'] for x in seams):.2f}"))
            print(rows[-1], flush=True)
    ray.shutdown()
    table(rows, list(rows[0].keys()))


if __name__ == "__main__":
    main()
