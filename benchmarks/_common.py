"""Shared helpers of the benchmarks: timing with device sync, table printing, the procedural sample."""
import os
import subprocess
import sys
import tempfile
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


def print_measurement(measure, parser):
    """Run a benchmark's ``measure(args) -> (title, rows, columns)`` on its parsed arguments and print the table."""
    title, rows, cols = measure(parser().parse_args())
    print(title)
    table(rows, cols)


def face_like(n, rng):
    """N points on a face-sized curved sheet (cm)."""
    u = rng.uniform(-1, 1, (n, 2))
    return np.c_[8 * u[:, 0], 10 * u[:, 1], 5 * (1 - 0.4 * u[:, 0] ** 2 - 0.25 * u[:, 1] ** 2)
                 + 2 * np.exp(-(u[:, 0] ** 2 + u[:, 1] ** 2) / 0.05)].astype(np.float32)


def simulator_parser(required: bool = True):
    """An argument parser with the simulator benchmarks' shared options, --bench-cases and --only."""
    import argparse
    ap = argparse.ArgumentParser()
    ap.add_argument("--bench-cases", metavar="CASES.json", required=required)
    ap.add_argument("--only", action="append", help="only this case (repeatable)")
    return ap


def simulated_captures(a):
    """(case, capture, face) for each case of the parsed arguments a (from :func:`simulator_parser`), made by the
    shared bench's simulator: the capture dict is ictscan.make_capture's (scans, landmarks, truth, poses, ...),
    face its ICT model (``face.landmarks``: the 68 landmark vertices).
    """
    ictscan, face, cases = bench_simulator(a.bench_cases, a.only)
    for case in cases:
        yield case, ictscan.make_capture(face, ictscan.Spec(**case)), face


def bench_simulator(cases_path, only=None):
    """The shared bench's simulator module (ictscan, imported at run time from beside CASES.json or from
    ../shared/bench, never copied), its ICT face model, and the cases of CASES.json (only: names to keep).
    """
    import json
    import os
    import sys
    bench = os.path.dirname(os.path.abspath(cases_path))
    shared_bench = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "bench")
    sys.path.insert(0, bench if os.path.exists(os.path.join(bench, "ictscan.py")) else shared_bench)
    import ictscan
    face = ictscan.ICTFace(os.path.join(os.path.dirname(ictscan.__file__), "..", "data", "ict-face", "ict_face_light.npz"))
    cases = [c for c in json.load(open(cases_path)) if not only or c["name"] in only]
    return ictscan, face, cases


def sample_arguments(ap) -> None:
    """The capture (optional) and the procedural sample's size and device, on argparse parser ``ap`` (read with
    ``sample_capture(a.capture, a.points, a.frames)``).
    """
    ap.add_argument("capture", nargs="?")
    ap.add_argument("--points", type=int, default=150_000)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--device", default="cpu")


def sample_capture(path: str | None, points: int, frames: int, *, texture: bool = False) -> str:
    """``path``, or the procedural sample of points x frames (usd_samples/make_sample.py, with its skin pattern as
    the points' colours when texture), made once in the temp folder; returns the capture's path.
    """
    if path:
        return path
    out = os.path.join(tempfile.gettempdir(), f"warpface-{'textured' if texture else 'profile'}-{points}x{frames}.usdc")
    if not os.path.exists(out):
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        subprocess.run([sys.executable, os.path.join(root, "usd_samples", "make_sample.py"), out, "--points",
                        str(points), "--frames", str(frames)] + (["--texture"] if texture else []), check=True,
                       capture_output=True)
    return out
