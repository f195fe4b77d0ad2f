"""The key-point RBF's prior on its own: how well each kernel-width rule carries the landmarks' true motion to the
rest of the face, and how much the head-motion estimate costs.

    python benchmarks/bench_widths.py --bench-cases ../shared/bench/public_cases.json [--only NAME]

Each case's capture comes from the shared bench's simulator (../shared/bench/ictscan.py, imported at run time,
never copied). The RBF (``warpface.rbf.fit_rbf``, the tracker's settings and lip split) interpolates the true
motion of the 68 landmark vertices, in the head's frame, onto 20000 true surface samples; the score is their
error against where they really went, split along the true normal (which the tracker's added key points and
surface projection remove) and across it (tangential: what only the prior decides). No scan noise, no
landmark noise and no key-point insertion: a measure of the interpolant, not of the tracker.

head: 'true' takes the simulator's head motion; 'plain' and 'far' estimate it from the scans as the tracker
does (``warpface.rigid.head_motion``), with equal sample weights and with HeadMotionSettings.reach_mm
(both with the default shared robust weights; ``benchmarks/bench_head.py`` scores the estimates themselves).
"""
import dataclasses
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import simulated_captures, simulator_parser, table  # noqa: E402

from warpface.keypoints import KeyPointSet  # noqa: E402
from warpface.lips import LipSplit  # noqa: E402
from warpface.nearest import FrameIndex  # noqa: E402
from warpface.rbf import evaluate_numpy, fit_rbf  # noqa: E402
from warpface.rigid import head_motion  # noqa: E402
from warpface.settings import HeadMotionSettings, RBFSettings  # noqa: E402

MMU = 10.0          # the simulator's stage unit is the centimetre
VARIANTS = {
    "one width x3": dict(contour_width=1.0, brow_width=1.0),
    "one width x2": dict(contour_width=1.0, brow_width=1.0, width_factor=2.0),
    "one width x4": dict(contour_width=1.0, brow_width=1.0, width_factor=4.0),
    "contour x1.5": dict(contour_width=1.5, brow_width=1.0),
    "brows x0.67": dict(contour_width=1.0),
    "contour x1.5, brows x0.67": dict(contour_width=1.5),
    "contour x1.75, brows x0.67 (default)": dict(),
}


def score(K0, Kt, ids, R, t, P0, Pt, Nt, rs, frames):
    """Mean true / tangential / normal error (mm) of the RBF of landmark motion Kt (T, K, 3) at samples P0."""
    kp = KeyPointSet(K0, Kt, np.ones(Kt.shape[:2], bool), ids, ["landmark"] * len(ids))
    lips = LipSplit.from_keypoints(K0, ids, depth=rs.lip_split_mm / MMU, reach=rs.lip_reach_mm / MMU)
    local = np.einsum("tji,tmj->tmi", R, Kt - t[:, None])
    model = fit_rbf(K0, local, kp.valid, rs, mm_per_unit=MMU, src_lip=lips.coordinate(K0),
                    width_scale=kp.width_scale(rs.contour_width, rs.brow_width))
    pl = lips.coordinate(P0)
    tot, tan, nor = [], [], []
    for f in frames:
        e = (evaluate_numpy(model, P0, f, point_lip=pl) @ R[f].T + t[f] - Pt[f]) * MMU
        en = (e * Nt[f]).sum(1)
        tot.append(np.linalg.norm(e, axis=1).mean())
        nor.append(np.abs(en).mean())
        tan.append(np.linalg.norm(e - en[:, None] * Nt[f], axis=1).mean())
    return np.mean(tot), np.mean(tan), np.mean(nor)


def main():
    ap = simulator_parser()
    ap.add_argument("--heads", default="true,plain,far", help="head-motion sources to score (default all three)")
    a = ap.parse_args()
    rows = []
    for case, cap, face in simulated_captures(a):
        T = len(cap["scans"])
        ids = np.arange(68)
        Kt = cap["verts"][:, face.landmarks].astype(np.float64)
        rng = np.random.default_rng(0)
        sub = rng.choice(cap["truth"].shape[1], min(20000, cap["truth"].shape[1]), replace=False)
        Pt = cap["truth"][:, sub].astype(np.float64)
        Nt = cap["truth_normals"][:, sub].astype(np.float64)
        frames = list(range(1, T, max(1, T // 10)))
        heads = {}
        for h in a.heads.split(","):
            if h == "true":
                # the pose relative to the reference frame: x_t = R_t R_0^T (x_0 - t_0) + t_t
                R0, t0 = cap["poses"][0]
                R = np.stack([p[0] @ R0.T for p in cap["poses"]])
                heads[h] = (R, np.stack([p[1] for p in cap["poses"]]) - np.einsum("tij,j->ti", R, t0))
            else:
                reach = HeadMotionSettings().reach_mm / MMU if h == "far" else 0.0
                L = np.stack(cap["landmarks"]).astype(np.float64)
                index = FrameIndex(cap["scans"], device="cpu")
                heads[h] = head_motion(index, cap["scans"][0], 0, L, np.isfinite(L).all(2), keypoint_reach=reach)
        for h, (R, t) in heads.items():
            for name, kw in VARIANTS.items():
                tot, tan, nor = score(Kt[0], Kt, ids, R, t, Pt[0], Pt, Nt,
                                      dataclasses.replace(RBFSettings(), **kw), frames)
                row = dict(case=case["name"], head=h, widths=name, true=f"{tot:.3f}", tangential=f"{tan:.3f}",
                           normal=f"{nor:.3f}")
                rows.append(row)
                print(row, flush=True)
    table(rows, list(rows[0].keys()))


if __name__ == "__main__":
    main()
