"""Every stage of the tracker, built, checked against a CPU reference and timed, then the whole run at three sizes.

    python benchmarks/bench_stages.py [--n 150000] [--frames 40] [--sizes 15000x10 50000x20 150000x40]
                                      [--devices cpu cuda:0] [--whole-devices cuda:0] [--skip-whole] [--quick]

Stages (each against its reference in the same run):
  RBF        Warp forward/inverse deformation vs scipy RBFInterpolator (float64), max relative difference checked
  nearest    Warp hash grid vs scipy cKDTree (exact distances compared)
  candidates the section 5.2 neighbourhood error sums (Warp hash-grid radius queries) vs cKDTree.query_ball_point
  GMM        one 2,000-point patch against a 4,000-point patch: warpface's GMM L2 vs pycpd's rigid CPD
  whole run  `warpface usd` on the procedural sample at each size, per device (with --texture also the same
             sample with its points' colours): read / track / write seconds,
             seconds per section 5 iteration with its split (candidates / refinement / RBF + nearest evaluation),
             peak CUDA pool memory, a numpy .npy save + load of the same arrays as the I/O floor, and the
             process start (a fresh interpreter importing Warp, OpenUSD and warpface and starting Warp on the
             device) as the wall time's floor

Work counted first (printed with each table): pair evaluations for RBF (N x M x T), the bytes the nearest and
I/O stages must move. Each kernel stage also prints its floor, that work at the rates of micro-kernels measured
on the same device in the same run (benchmarks/floors.py), and its measured time's ratio to it. Prints one table per stage; benchmarks/RESULTS.md keeps them with the card and the date.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from scipy.spatial import cKDTree

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
import bench_gmm  # noqa: E402
import bench_nearest  # noqa: E402
import bench_rbf  # noqa: E402
from _common import devices, face_like, table, timeit  # noqa: E402
from floors import describe, rates, versus  # noqa: E402


def stage_candidates(n: int, devs, candidates: int = 4000, radius: float = 1.0):
    """Neighbourhood error sums of ``candidates`` points within ``radius`` (cm) over n reference points."""
    from warpface.insertion import _neighbourhood
    from warpface.nearest import PointIndex
    rng = np.random.default_rng(1)
    X = face_like(n, rng)
    err = rng.gamma(2.0, 0.05, n).astype(np.float32)
    q = np.sort(rng.choice(n, candidates, replace=False))
    t0 = time.perf_counter()
    tree = cKDTree(X)
    nb = tree.query_ball_point(X[q], radius)
    ref = np.array([err[i].astype(np.float64).sum() for i in nb])
    t_ref = time.perf_counter() - t0
    rows = []
    for dev in devs:
        idx = PointIndex(X, device=dev)
        total, _, count = _neighbourhood(idx, err, q, radius)
        rel = float(np.abs(total - ref).max() / ref.max())
        t = timeit(lambda: _neighbourhood(idx, err, q, radius), dev, repeat=5)
        # floor: one distance test and one error read per neighbour
        r = rates(dev)
        floor = r.seconds(dists=float(count.sum()), nbytes=float(count.sum()) * 4 + candidates * 24)
        rows.append(dict(device=dev, candidates=candidates, mean_neighbours=f"{count.mean():.0f}",
                         ms=f"{t * 1e3:.2f}", **versus(t, floor), ckdtree_ms=f"{t_ref * 1e3:.0f}",
                         speedup=f"{t_ref / t:.1f}x", max_rel_err=f"{rel:.1e}", rates=describe(r)))
    return (f"candidates: neighbourhood error sums, {candidates} candidates within R={radius} cm of {n} points "
            f"(cKDTree: build + query_ball_point + sums); floor: one distance test per neighbour", rows,
            ["device", "candidates", "mean_neighbours", "ms", "floor_ms", "x_floor", "ckdtree_ms", "speedup",
             "max_rel_err", "rates"])


def _run(cap, out, device, iterations, chunk=0):
    rep = out + ".json"
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "warpface", "usd", cap, out, "--device", device, "--quiet",
                        "--iterations", str(iterations), "--report", rep]
                       + (["--frames-per-chunk", str(chunk)] if chunk else []), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode:
        raise SystemExit(p.stderr)
    return wall, json.load(open(rep))


def _io_floor(path_npz_dir, points, frames):
    """Seconds to np.save + np.load the capture's scans and the output's points/error (the bytes I/O must move)."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(frames, points, 3)).astype(np.float32)
    e = rng.normal(size=(frames, points)).astype(np.float32)
    f = os.path.join(path_npz_dir, "floor.npy")
    t0 = time.perf_counter()
    for arr in (a, a, e):          # the scans in, the tracked points and the error out
        np.save(f, arr)
        np.load(f)
    return time.perf_counter() - t0


def _start_floor(device: str, repeats: int = 3) -> float:
    """Seconds for a fresh interpreter to import what `warpface usd` imports and start Warp on the device.

    Best of ``repeats``: the part of a whole run that no tracking or I/O change can remove.
    """
    code = ("import warp as wp, pxr.Usd, warpface.pipeline, warpface.usd; wp.config.quiet = True; wp.init(); "
            f"wp.zeros(1, device={device!r}); wp.synchronize()")
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
        best = min(best, time.perf_counter() - t0)
    return best


def stage_whole(sizes, devs, iterations: int, chunk: int = 0, texture: bool = False):
    rows = []
    d = tempfile.mkdtemp()
    start = {dev: _start_floor(dev) for dev in devs}
    for size in sizes:
        n, t = (int(v) for v in size.lower().split("x"))
        floor = _io_floor(d, n, t)
        runs = [(False, c) for c in ([0, chunk] if chunk else [0])] + ([(True, 0)] if texture else [])
        for textured in sorted({r[0] for r in runs}):
            cap = os.path.join(d, f"cap-{n}-{t}{'-tex' if textured else ''}.usdc")
            subprocess.run([sys.executable, os.path.join(ROOT, "usd_samples", "make_sample.py"), cap, "--points",
                            str(n), "--frames", str(t)] + (["--texture"] if textured else []), check=True,
                           capture_output=True)
        for dev in devs:
            for textured, c in runs:
                cap = os.path.join(d, f"cap-{n}-{t}{'-tex' if textured else ''}.usdc")
                wall, r = _run(cap, os.path.join(d, f"out-{n}-{dev.replace(':', '')}-{c}-{int(textured)}.usdc"), dev,
                               iterations, c)
                its = [x for x in r["iterations"][1:] if "stage_seconds" in x]
                split = {k: np.mean([x["stage_seconds"][k] for x in its]) for k in ("candidates", "refine", "evaluate")} \
                    if its else {}
                peak = r.get("peak_device_bytes")
                rows.append(dict(size=f"{n}x{t}", device=dev, chunk=c or "-", colours="yes" if textured else "-",
                                 wall_s=f"{wall:.2f}", start_s=f"{start[dev]:.2f}",
                                 read_s=r["read_seconds"], track_s=r["track_seconds"], write_s=r["write_seconds"],
                                 npy_io_floor_s=f"{floor:.2f}",
                                 s_per_iter=f"{np.mean([x['seconds'] for x in its]):.2f}" if its else "-",
                                 cand_s=f"{split.get('candidates', 0):.3f}", refine_s=f"{split.get('refine', 0):.3f}",
                                 eval_s=f"{split.get('evaluate', 0):.3f}", iters=len(its),
                                 peak_GB="-" if peak is None else f"{peak / 1e9:.2f}", mean_mm=r["mean_mm"]))
    return (f"whole `warpface usd` run (procedural sample, --iterations {iterations}); s_per_iter split into "
            f"candidates / refinement / evaluation (RBF fit + deformation + nearest); start_s: a fresh interpreter "
            f"importing Warp, OpenUSD and warpface and starting Warp on the device, the floor of wall_s", rows,
            ["size", "device", "chunk", "colours", "wall_s", "start_s", "read_s", "track_s", "write_s", "npy_io_floor_s", "s_per_iter",
             "cand_s", "refine_s", "eval_s", "iters", "peak_GB", "mean_mm"])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=150_000, help="points per frame of the kernel stages")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--centres", type=int, nargs="+", default=[500])
    ap.add_argument("--cpu-frames", type=int, default=1, help="frames timed on the CPU backend (scaled to --frames)")
    ap.add_argument("--sizes", nargs="+", default=["15000x10", "50000x20", "150000x40"])
    ap.add_argument("--iterations", type=int, default=8, help="section 5 iterations of the whole runs (default 8)")
    ap.add_argument("--frames-per-chunk", type=int, default=0, help="also run each size streaming this many frames")
    ap.add_argument("--devices", nargs="+", default=None)
    ap.add_argument("--whole-devices", nargs="+", default=None, help="devices of the whole runs (default: --devices)")
    ap.add_argument("--skip-whole", action="store_true")
    ap.add_argument("--texture", action="store_true", help="also run each size with the sample's skin pattern as its "
                    "points' colours (the colour term of the registration)")
    ap.add_argument("--quick", action="store_true", help="small sizes: a smoke run of the script itself")
    a = ap.parse_args()
    if a.quick:
        a.n, a.frames, a.sizes, a.iterations = 5000, 4, ["3000x3"], 1
    devs = a.devices or devices()
    if a.devices:
        devices()      # initialise Warp quietly
    print(f"work: RBF {a.n} x {max(a.centres)} x {a.frames} = {a.n * max(a.centres) * a.frames / 1e9:.1f} G pair "
          f"evaluations per direction; nearest {a.n * a.frames / 1e6:.1f} M queries; I/O "
          f"{a.n * a.frames * 28 / 1e6:.0f} MB (scans in, points + error out, float32)\n")
    stages = [
        lambda: bench_rbf.measure(argparse.Namespace(n=a.n, frames=a.frames, centres=a.centres, cpu_frames=a.cpu_frames,
                                                     devices=devs)),
        lambda: bench_nearest.measure(argparse.Namespace(n=a.n, frames=a.frames, cpu_frames=a.cpu_frames, devices=devs)),
        lambda: stage_candidates(a.n, devs),
        lambda: bench_gmm.measure(argparse.Namespace(source=2000, target=4000, devices=devs)),
    ]
    if not a.skip_whole:
        stages.append(lambda: stage_whole(a.sizes, a.whole_devices or devs, a.iterations, a.frames_per_chunk,
                                          a.texture))
    for st in stages:
        title, rows, cols = st()
        print(title)
        table(rows, cols)
        print(flush=True)


if __name__ == "__main__":
    main()
