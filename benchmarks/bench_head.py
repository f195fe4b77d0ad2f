"""The rigid head-motion estimate against the simulator's true head pose.

    python benchmarks/bench_head.py --bench-cases ../shared/bench/public_cases.json [--only NAME]
    python benchmarks/bench_head.py --bench-cases benchmarks/extra_cases.json
    python benchmarks/bench_head.py --masks tune|holdout

--masks takes the face-mask captures of benchmarks/realistic.py instead (no scalp, neck or ears; speech; their own
landmark schemes), each with its true poses; there "reach" weighs by the distance to the landmarks only where the
scheme has iBUG's jaw contour, as the tracker does, and gives equal weights elsewhere.

Each case's capture comes from the shared bench's simulator (../shared/bench/ictscan.py, imported at run time,
never copied), which keeps every frame's true pose. ``warpface.rigid.head_motion`` estimates it from the scans and
the noisy landmarks, as the tracker does; the score is the distance (mm) between where the estimated and the true
pose put 5000 reference scan points, as a mean over the non-reference frames and at the worst frame. Variants:

  landmarks:       the landmark Kabsch fit that seeds the ICP (no ICP);
  equal:           equal sample weights, per-frame robust weights;
  reach:           HeadMotionSettings.reach_mm weights, per-frame robust weights;
  reach + shared:  the same, then each sample's robust weight scaled by its mean over all frames (the default);
  equal + shared:  equal sample weights with the shared robust weights.

The ratio column is each variant's mean error over the reach variant's.
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import simulated_captures, simulator_parser, table  # noqa: E402

from warpface.nearest import FrameIndex  # noqa: E402
from warpface.rigid import head_motion  # noqa: E402
from warpface.settings import HeadMotionSettings  # noqa: E402

MMU = 10.0          # the simulator's stage unit is the centimetre
REACH = HeadMotionSettings().reach_mm / MMU
VARIANTS = {
    "landmarks": dict(iterations=0),
    "equal": dict(shared_after=None),
    "reach": dict(keypoint_reach=REACH, shared_after=None),
    "reach + shared (default)": dict(keypoint_reach=REACH),
    "equal + shared": dict(),
}


def pose_error(R, t, poses, X):
    """(T - 1,) mean distance (mm) between the estimated (R (T, 3, 3), t (T, 3)) and the true relative poses at
    points X (n, 3) of the reference frame 0.
    """
    R0, t0 = poses[0]
    out = []
    for f in range(1, len(poses)):
        Rt = poses[f][0] @ R0.T
        tt = poses[f][1] - Rt @ t0
        out.append(np.linalg.norm(X @ R[f].T + t[f] - (X @ Rt.T + tt), axis=1).mean() * MMU)
    return np.array(out)


def _mask_captures(which: str):
    """(case, capture, has the jaw contour) for benchmarks/realistic.py's face-mask cases: the capture dict has
    scans, landmarks (T, K, 3) and poses, as the simulator's.
    """
    import realistic
    face = realistic.Face()
    for case in realistic.TUNE if which == "tune" else realistic.HOLDOUT:
        sim = realistic.make_case(face, case)
        yield {"name": case.name}, sim, case.scheme == "ibug68"


def main():
    ap = simulator_parser(required=False)
    ap.add_argument("--masks", choices=("tune", "holdout"), help="benchmarks/realistic.py's face-mask cases")
    a = ap.parse_args()
    if (a.masks is None) == (a.bench_cases is None):
        ap.error("give one of --bench-cases and --masks")
    captures = (((c, cap, True) for c, cap, _ in simulated_captures(a)) if a.masks is None
                else ((c, cap, contour) for c, cap, contour in _mask_captures(a.masks)
                      if not a.only or c["name"] in a.only))
    rows = []
    for case, cap, contour in captures:
        L = np.stack(cap["landmarks"]).astype(np.float64)
        index = FrameIndex(cap["scans"], device="cpu")
        X = cap["scans"][0][np.random.default_rng(1).choice(len(cap["scans"][0]), 5000, replace=False)]
        base = None
        for name, kw in VARIANTS.items():
            if not contour and "keypoint_reach" in kw:
                kw = {k: v for k, v in kw.items() if k != "keypoint_reach"}
            R, t = head_motion(index, cap["scans"][0], 0, L, np.isfinite(L).all(2), **kw)
            e = pose_error(R, t, cap["poses"], X.astype(np.float64))
            base = e.mean() if name == "reach" else base
            rows.append(dict(case=case["name"], variant=name, mean_mm=f"{e.mean():.3f}", worst_frame_mm=f"{e.max():.3f}",
                             _mean=e.mean()))
        for r in rows[-len(VARIANTS):]:
            r["ratio"] = f"{r.pop('_mean') / base:.2f}"
        for r in rows[-len(VARIANTS):]:
            print(r, flush=True)
    table(rows, ["case", "variant", "mean_mm", "worst_frame_mm", "ratio"])


if __name__ == "__main__":
    main()
