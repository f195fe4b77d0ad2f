"""Motion transfer measured against ground truth on the ICT face model (../shared/data/ict-face).

    python benchmarks/bench_transfer.py [--pairs 3] [--frames 12] [--set public|holdout|unseen] [--seed S]
        [--source mesh|points] [--identity-scale 1.0 1.4] [--methods displacement reference ...]

Source: identity A with an expression sequence, perfectly tracked (its own vertices); target: identity B,
neutral; truth: identity B with the same expression weights. Relative error = sum |pred - true| / sum |true - rest|
over B's face area and all frames. Methods: warpface 'displacement', the paper's section 6, and a simple
reference that copies the nearest source displacement through a landmark thin-plate map.
"""
import argparse
import os
import sys

import numpy as np
from scipy.interpolate import RBFInterpolator
from scipy.spatial import cKDTree

sys.path.insert(0, os.path.dirname(__file__))
from _common import table  # noqa: E402

from warpface import TrackedKeypoints, TrackedScene  # noqa: E402
from warpface.geometry import Topology  # noqa: E402
from warpface.settings import TransferSettings  # noqa: E402
from warpface.transfer import transfer_motion  # noqa: E402

NPZ = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "ict-face", "ict_face_light.npz")
SEQUENCES = [
    {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "cheekSquint_L": 0.5, "cheekSquint_R": 0.5},
    {"jawOpen": 0.7, "browInnerUp_L": 0.8, "browInnerUp_R": 0.8},
    {"mouthFunnel": 0.8, "eyeBlink_L": 1.0, "mouthLeft": 0.5},
]
# a second set, built after the method (and then used to pick the ICP's rounds and its two-way pull): other
# identities (seeds 300+) and other expressions
HOLDOUT = [
    {"mouthPucker": 0.9, "browDown_L": 0.7, "browDown_R": 0.7},
    {"jawOpen": 0.5, "mouthSmile_L": 0.8},
    {"mouthStretch_L": 0.8, "mouthStretch_R": 0.8, "eyeSquint_L": 0.6, "eyeSquint_R": 0.6},
    {"cheekPuff_L": 0.8, "cheekPuff_R": 0.8, "noseSneer_L": 0.6},
    {"mouthFrown_L": 0.8, "mouthFrown_R": 0.8, "eyeWide_L": 0.7, "eyeWide_R": 0.7},
    {"jawLeft": 0.6, "mouthRollLower": 0.7},
]
# a third set, kept out of every choice of the method (the point-cloud normals' orientation included): other
# identities (seeds 700+) and expressions neither set above uses
UNSEEN = [
    {"mouthUpperUp_L": 0.8, "mouthUpperUp_R": 0.8, "eyeBlink_R": 1.0},
    {"jawRight": 0.5, "mouthLowerDown_L": 0.7, "mouthLowerDown_R": 0.7},
    {"mouthPress_L": 0.8, "mouthPress_R": 0.8, "browOuterUp_L": 0.8, "browOuterUp_R": 0.8},
    {"jawForward": 0.6, "mouthShrugUpper": 0.7, "mouthDimple_L": 0.6},
]
METHODS = {
    "displacement": dict(),
    "tracked": dict(correspondence="tracked"),
    "landmarks": dict(correspondence="landmarks"),
    "paper": dict(method="paper"),
}


def _points_on(S, tris, n, rng):
    """N points (T, n, 3) sampled on the meshes S (T, V, 3): one barycentric sample per point, followed through the
    frames (a perfectly tracked point cloud).
    """
    v = S[0]
    area = np.linalg.norm(np.cross(v[tris[:, 1]] - v[tris[:, 0]], v[tris[:, 2]] - v[tris[:, 0]]), axis=1)
    tri = rng.choice(len(tris), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    return np.einsum("nk,tnkd->tnd", bary, S[:, tris[tri]])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--npz", default=NPZ)
    ap.add_argument("--set", choices=("public", "holdout", "unseen"), default="public",
                    help="public: --pairs of the first set (seeds 100+); holdout: 6 pairs (seeds 300+); unseen: 4 pairs "
                         "(seeds 700+) that no choice of the method looked at")
    ap.add_argument("--methods", nargs="+", choices=(*METHODS, "reference"), default=(*METHODS, "reference"),
                    help="which to run (default all): warpface's correspondences, the paper's section 6, the "
                         "nearest-copy reference")
    ap.add_argument("--seed", type=int, default=0, help="seed of the surface correspondence's ICP steering points")
    ap.add_argument("--source", choices=("mesh", "points"), default="mesh",
                    help="mesh: the source is A's own mesh; points: 60k points sampled on it (a tracked point cloud, "
                         "no topology), the target B's mesh")
    ap.add_argument("--identity-scale", type=float, nargs="+", default=[1.0],
                    help="B's identity weights times this, one value per pair (cycled): B further from the mean face")
    a = ap.parse_args()
    d = np.load(a.npz)
    names = [str(s) for s in d["expression_names"]]
    fe = int(d["face_vertex_end"])
    lm = d["landmarks68"]
    counts, indices = d["face_vertex_counts"], d["face_vertex_indices"]
    tris = Topology(counts, indices).triangles()
    tris = tris[(tris < fe).all(1)]                     # the face region's triangles
    rows = []
    seqs, base = {"public": (SEQUENCES, 100), "holdout": (HOLDOUT, 300), "unseen": (UNSEEN, 700)}[a.set]
    for p in range(a.pairs if a.set == "public" else len(seqs)):
        rng = np.random.default_rng(base + p)
        wa, wb = rng.normal(size=100), rng.normal(size=100) * a.identity_scale[p % len(a.identity_scale)]
        A = d["neutral"] + np.tensordot(wa, d["identity_deltas"], axes=1)
        B = d["neutral"] + np.tensordot(wb, d["identity_deltas"], axes=1)
        seq = {k: v for k, v in seqs[p % len(seqs)].items() if k in names}
        amp = np.sin(np.linspace(0, np.pi, a.frames)) ** 2
        E = [sum(w * amp[f] * d["expression_deltas"][names.index(k)] for k, w in seq.items()) for f in range(a.frames)]
        S = np.stack([A + e for e in E])[:, :fe]
        truth = np.stack([B + e for e in E])[:, :fe]
        F = a.frames
        topology = Topology(np.full(len(tris), 3, np.int32), tris.astype(np.int32).ravel())
        if a.source == "points":
            S, topology = _points_on(S, tris, 60_000, np.random.default_rng(900 + p)), None
        kp = TrackedKeypoints(positions=np.stack([A[lm] + e[lm] for e in E]).astype(np.float32), ids=np.arange(68),
                              origin=["landmark"] * 68, valid=np.ones((F, 68), bool), confidence=np.ones((F, 68)))
        src = TrackedScene(times=np.arange(F, dtype=float), points=S.astype(np.float32), reference_time=0.0,
                           topology=topology, keypoints=kp)
        T0 = B[:fe]
        denom = np.linalg.norm(truth - T0[None], axis=2).sum()
        res = {}
        for label in a.methods:
            if label == "reference":
                continue
            st = TransferSettings(device="cpu", seed=a.seed, **METHODS[label])
            pred = transfer_motion(src, T0, B[lm], np.arange(68), st, target_triangles=tris)
            res[label] = np.linalg.norm(pred - truth, axis=2).sum() / denom
        # reference: target -> source by a landmark thin-plate map, copy the nearest source displacement
        if "reference" in a.methods:
            m = RBFInterpolator(B[lm], A[lm], kernel="thin_plate_spline", degree=1)
            nn = cKDTree(S[0]).query(m(T0))[1]
            pred = T0[None] + (S - S[0][None])[:, nn]
            res["nearest-copy reference"] = np.linalg.norm(pred - truth, axis=2).sum() / denom
        for k, v in res.items():
            rows.append(dict(pair=p, expressions="+".join(seq), method=k, relative_error=f"{v:.4f}"))
    print(f"motion transfer on ICT identities, {a.frames} frames per pair (lower is better; goal <= 0.05)")
    table(rows, ["pair", "expressions", "method", "relative_error"])


if __name__ == "__main__":
    main()
