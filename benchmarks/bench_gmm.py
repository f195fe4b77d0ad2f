"""Local GMM L2 refinement of one skin patch: warpface (Warp, CPU/CUDA) against pycpd's rigid CPD (numpy).

    python benchmarks/bench_gmm.py [--source 2000] [--target 4000]

A bumpy 1 cm skin patch (source, 2000 points) is moved by a known rigid motion (about 1.5 mm, mostly sliding)
and resampled as a 2 cm target patch (4000 points, 0.1 mm noise). Both methods start from the identity in the
same normalised frame. Reported: seconds, and the correspondence error of the source points (mm).
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import devices, print_measurement  # noqa: E402
from floors import describe, rates  # noqa: E402

from warpface.registration import make_patch_pairs, register_rigid  # noqa: E402
from warpface.rigid import rotation  # noqa: E402


def patch(rng, n, r):
    u = rng.uniform(-r, r, (6 * n, 2))
    u = u[np.linalg.norm(u, axis=1) < r][:n]
    x, y = u[:, 0], u[:, 1]
    z = 0.08 * (x ** 2 + y ** 2) + 0.25 * np.exp(-((x - 0.3) ** 2 + (y - 0.2) ** 2) / 0.08) \
        - 0.15 * np.exp(-((x + 0.4) ** 2 + (y + 0.3) ** 2) / 0.05)
    return np.c_[u, z]


SIGMAS = (0.15, 0.08, 0.04)


def _pair_count(pp, sigmas, iterations, trials, reach):
    """Gauss terms one register_rigid call must evaluate: per scale, 1 + iterations x trials transforms (and one
    more at the end), each over the pairs within reach x 2 sigma (all m x n pairs with reach None), counted at
    the start pose.
    """
    from scipy.spatial import cKDTree
    x, y = pp.src.numpy(), pp.tgt.numpy()
    per = []
    for s in sigmas:
        per.append(len(x) * len(y) if reach is None else
                   float(cKDTree(x).count_neighbors(cKDTree(y), reach * 2.0 * s)))
    return sum(p * (1 + iterations * trials) for p in per) + per[-1]


def parser():
    ap = argparse.ArgumentParser()
    ap.add_argument("--source", type=int, default=2000)
    ap.add_argument("--target", type=int, default=4000)
    return ap


def measure(a):
    """(title, rows, columns) of this benchmark for parsed arguments ``a``."""
    rng = np.random.default_rng(0)
    src = patch(rng, a.source, 1.0)                      # cm
    R = rotation(np.array([0.02, -0.03, 0.05]))
    t = np.array([0.12, -0.08, 0.01])                    # ~1.5 mm, mostly along the surface
    truth = src @ R.T + t
    tgt = patch(rng, a.target, 2.0) @ R.T + t + rng.normal(scale=0.01, size=(a.target, 3))
    rows = [dict(method="none", device="-", seconds="-", err_mm=f"{np.linalg.norm(src - truth, axis=1).mean() * 10:.3f}")]
    for dev in (getattr(a, "devices", None) or devices()):
        pp = make_patch_pairs([src / 1.0], [tgt / 1.0], device=dev)
        # the default sums only pairs within 3 x 2 sigma (hash grid); reach None is the exact double sum
        for label, reach in (("", 3.0), (", exact sums", None)):
            register_rigid(pp, (0.3,), iterations=1, reach=reach)          # compile / warm up
            t0 = time.perf_counter()
            Rw, tw, _ = register_rigid(pp, SIGMAS, iterations=12, accel=(1.0, 3.0), reach=reach)
            dt = time.perf_counter() - t0
            est = src @ Rw[0].T + tw[0]
            r = rates(dev)
            floor = r.seconds(pairs=_pair_count(pp, SIGMAS, 12, 2, reach))
            rows.append(dict(method="warpface rigid GMM L2" + label, device=dev, seconds=f"{dt:.3f}",
                             err_mm=f"{np.linalg.norm(est - truth, axis=1).mean() * 10:.3f}",
                             floor_s=f"{floor:.3g}", x_floor=f"{dt / floor:.1f}", rates=describe(r)))
    try:
        from pycpd import RigidRegistration
        t0 = time.perf_counter()
        reg = RigidRegistration(X=tgt, Y=src, max_iterations=100, tolerance=1e-6)
        TY, _ = reg.register()
        dt = time.perf_counter() - t0
        rows.append(dict(method="pycpd rigid CPD", device="cpu (numpy)", seconds=f"{dt:.3f}",
                         err_mm=f"{np.linalg.norm(TY - truth, axis=1).mean() * 10:.3f}"))
    except ImportError:
        rows.append(dict(method="pycpd (not installed)", device="-", seconds="-", err_mm="-"))
    ref = next((float(r["seconds"]) for r in rows if r["method"].startswith("pycpd") and r["seconds"] != "-"), None)
    for r in rows:
        if ref and r["seconds"] not in ("-",) and r["method"].startswith("warpface"):
            r["speedup_vs_pycpd"] = f"{ref / float(r['seconds']):.1f}x"
    return (f"one {a.source}-point patch against one {a.target}-point patch; floor: one Gauss term per pair within "
            "reach of every Gauss transform of the schedule", rows,
            ["method", "device", "seconds", "err_mm", "floor_s", "x_floor", "speedup_vs_pycpd", "rates"])


if __name__ == "__main__":
    print_measurement(measure, parser)
