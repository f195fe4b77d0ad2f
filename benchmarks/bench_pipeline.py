"""The whole `warpface usd` run on a procedural capture, per stage, on each device.

    python benchmarks/bench_pipeline.py [--points 150000] [--frames 40] [--iterations 3]

Writes the capture with usd_samples/make_sample.py, then times read, track (per iteration) and write.
The reference is the same run on the CPU backend at a smaller size (scaled by point count x frames).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def run(cap, out, device, iterations, chunk=0):
    rep = out + ".json"
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "warpface", "usd", cap, out, "--device", device, "--iterations",
                        str(iterations), "--quiet", "--report", rep]
                       + (["--frames-per-chunk", str(chunk)] if chunk else []), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode:
        raise SystemExit(p.stderr)
    r = json.load(open(rep))
    it = [x["seconds"] for x in r["iterations"][1:]]
    return dict(device=device, chunk=chunk or "-", wall_s=round(wall, 2), read_s=r["read_seconds"], track_s=r["track_seconds"],
                write_s=r["write_seconds"], s_per_iteration=round(sum(it) / max(len(it), 1), 2),
                mean_mm=r["mean_mm"], keypoints=r["keypoints"],
                peak_GB=None if r.get("peak_device_bytes") is None else round(r["peak_device_bytes"] / 1e9, 2))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=150_000)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--devices", nargs="+", default=None)
    ap.add_argument("--frames-per-chunk", type=int, default=0,
                    help="also run each device streaming this many frames at a time (peak memory vs. whole capture)")
    a = ap.parse_args()
    import warp as wp
    wp.config.quiet = True
    devs = a.devices or (["cpu"] + (["cuda:0"] if wp.is_cuda_available() else []))
    d = tempfile.mkdtemp()
    cap = os.path.join(d, "cap.usdc")
    subprocess.run([sys.executable, os.path.join(ROOT, "usd_samples", "make_sample.py"), cap, "--points", str(a.points),
                    "--frames", str(a.frames)], check=True, capture_output=True)
    rows = [run(cap, os.path.join(d, f"out-{dev.replace(':', '')}.usdc"), dev, a.iterations) for dev in devs]
    if a.frames_per_chunk:
        rows += [run(cap, os.path.join(d, f"out-{dev.replace(':', '')}-c.usdc"), dev, a.iterations, a.frames_per_chunk)
                 for dev in devs]
    print(f"warpface usd, procedural capture {a.points} points x {a.frames} frames, {a.iterations} insertion iterations")
    cols = list(rows[0])
    print("  ".join(cols))
    for r in rows:
        print("  ".join(str(r[c]) for c in cols))


if __name__ == "__main__":
    main()
