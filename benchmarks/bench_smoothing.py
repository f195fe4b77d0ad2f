"""The key-point low-pass on the landmarks alone: fixed widths against the widths cross-validation picks.

    python benchmarks/bench_smoothing.py --bench-cases ../shared/bench/public_cases.json [--only NAME]
    python benchmarks/bench_smoothing.py --bench-cases ... --head-frame --neighbours 4

Each case's capture comes from the shared bench's simulator (../shared/bench/ictscan.py, imported at run time,
never copied). Its noisy landmarks are low-passed (``warpface.temporal.lowpass``, the moving average, or the local
quadratic with --degree 2) at fixed widths and at the one ``warpface.temporal.choose_sigma`` picks by generalised
cross-validation; the score is the mean 3-D distance (mm) to the true landmark vertices over all frames. The
cv_over_best column compares the cross-validated pick with the best fixed width of the same run.

--head-frame takes the simulator's true head motion out first (the tracker takes out its own estimate) and adds
the per-landmark widths of ``warpface.temporal.choose_sigmas`` (each landmark's GCV pooled with its nearest,
--neighbours in all); scores are then also given for the displacements K^t - K^0 that the RBF interpolates
(disp_*), with the per-landmark / one-width ratio of the same run.
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import simulated_captures, simulator_parser, table  # noqa: E402

from warpface.keypoints import KeyPointSet  # noqa: E402
from warpface.temporal import choose_sigma, choose_sigmas, lowpass  # noqa: E402

WIDTHS = (0.75, 1.0, 1.5, 2.0, 3.0)


def main():
    ap = simulator_parser()
    ap.add_argument("--degree", type=int, choices=(0, 2), default=0, help="0: moving average (default); 2: quadratic")
    ap.add_argument("--head-frame", action="store_true", help="smooth in the head's frame; add per-landmark widths")
    ap.add_argument("--neighbours", type=int, default=4, help="per-landmark widths: landmarks pooled (default 4)")
    a = ap.parse_args()
    rows = []
    for case, cap, model in simulated_captures(a):
        L = np.stack(cap["landmarks"]).astype(np.float64) * 10.0                     # mm
        truth = cap["verts"][:, model.landmarks] * 10.0
        if a.head_frame:
            R = np.stack([p[0] for p in cap["poses"]])
            t = np.stack([p[1] for p in cap["poses"]]) * 10.0
            L, truth = (np.einsum("tji,tkj->tki", R, x - t[:, None]) for x in (L, truth))
        T, K = L.shape[:2]
        times = np.arange(T, dtype=np.float64)
        kp = KeyPointSet(L[0].copy(), L.copy(), np.ones((T, K), bool), np.arange(K), ["landmark"] * K)
        smooth = lambda s: lowpass(kp, s, times, 0, degree=a.degree).frames                  # noqa: E731
        err = lambda s: float(np.linalg.norm(smooth(s) - truth, axis=2).mean())             # noqa: E731
        row = dict(case=case["name"], frames=T, raw=f"{err(0.0):.2f}")
        fixed = {s: err(s) for s in WIDTHS}
        row.update({f"sigma {s:g}": f"{e:.2f}" for s, e in fixed.items()})
        pick = choose_sigma(kp, times, a.degree)
        best = min(fixed.values())
        row.update(cross_validated=f"{err(pick):.2f} ({pick:g})", best_fixed=f"{best:.2f}",
                   cv_over_best=f"{err(pick) / best:.3f}")
        if a.head_frame:
            per = choose_sigmas(kp, times, a.degree, neighbours=a.neighbours)
            disp = lambda s: float(np.linalg.norm((smooth(s)[1:] - smooth(s)[0]) - (truth[1:] - truth[0]),  # noqa: E731
                                                  axis=2).mean())
            row.update(per_landmark=f"{err(per):.2f} ({per.min():g}-{per.max():g})",
                       disp_one=f"{disp(pick):.2f}", disp_per_landmark=f"{disp(per):.2f}",
                       disp_ratio=f"{disp(per) / disp(pick):.3f}")
        rows.append(row)
        print(row, flush=True)
    table(rows, list(rows[0].keys()))


if __name__ == "__main__":
    main()
