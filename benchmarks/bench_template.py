"""Template tracking measured on the ICT face model: a capture of identity A, tracked with identity B's head as the
template (same ICT topology, another shape).

    python benchmarks/bench_template.py [--pairs 2] [--frames 8] [--points 100000]

The capture comes from warpface's virtual scanner (the truth of every surface point is known). Scores, in mm over
the non-reference frames and the template's narrow-face vertices (ICT's `narrow_face_vertex_end`: no scalp, ears
or neck, which the frontal rig barely sees):
  template true:   distance from each template vertex to where its fitted surface point really went
                   (the point of A's reference mesh closest to the fitted vertex, carried by A's animation);
  template normal: that error's component along A's surface normal;
  scan true:       the same for the tracked scan points (the ordinary `warpface usd` output of the same run), over
                   all of them and at the scan points nearest the template's vertices;
  semantic fit:    distance from the fitted template vertex to A's vertex with the same index (how well the fit
                   put each vertex on its anatomical counterpart; not a tracking error).
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import table  # noqa: E402
from bench_landmarks import SEQUENCES, ICTFace  # noqa: E402

from warpface.capture import Capture  # noqa: E402
from warpface.nearest import nearest  # noqa: E402
from warpface.render import MeshCaster  # noqa: E402
from warpface.settings import TrackSettings  # noqa: E402
from warpface.synth import ScannerSettings, barycentric_points, synthesize  # noqa: E402
from warpface.template import track_template  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--landmark-noise-mm", type=float, default=1.0)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    face = ICTFace()
    nf = len(face.d["neutral"])
    narrow = int(face.d["narrow_face_vertex_end"])     # the face proper: no scalp, ears or neck
    face_tris = face.triangles[face.scan_triangles]
    rows = []
    for p in range(a.pairs):
        V = face.sequence(400 + p, a.frames, SEQUENCES[p % len(SEQUENCES)])
        B = face.sequence(500 + p, 1, {})[0]
        syn = synthesize(V, face.triangles, settings=ScannerSettings(points=a.points, seed=p), mm_per_unit=10.0,
                         device=a.device, scan_triangles=face.scan_triangles, landmark_vertices=face.landmarks)
        rng = np.random.default_rng(p)
        kp = syn.landmarks + rng.normal(0, a.landmark_noise_mm / 10.0, syn.landmarks.shape).astype(np.float32)
        cap = Capture(path=f"ict-{p}", scan_prim="/Capture/scan", keypoints_prim="/Capture/landmarks", times=syn.times,
                      scans=syn.scans, keypoints=kp, keypoint_ids=np.arange(68), meters_per_unit=0.01)
        used = np.unique(face_tris)
        remap = -np.ones(nf, np.int64)
        remap[used] = np.arange(len(used))
        template = dict(points=B[used], landmarks=B[face.landmarks], ids=np.arange(68),
                        topology=(np.full(len(face_tris), 3, np.int32), remap[face_tris].ravel().astype(np.int32)),
                        st=None)
        t0 = time.perf_counter()
        res, scan_res = track_template(cap, template, TrackSettings(device=a.device))
        secs = time.perf_counter() - t0
        # truth of the template: the closest point of A's reference mesh, carried by A's animation
        mc = MeshCaster(V[0], face_tris, device=a.device)
        f0, b0 = mc.closest(res.points[0])
        truth = np.stack([barycentric_points(V[t], face_tris, f0, b0) for t in range(a.frames)])
        normals = np.cross(*(V[:, face_tris[f0, k]] - V[:, face_tris[f0, 2]] for k in (0, 1)))
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        inner = used < narrow
        d = (res.points - truth)[1:, inner]
        t_true = np.linalg.norm(d, axis=-1).mean() * 10
        t_norm = np.abs((d * normals[1:, inner]).sum(-1)).mean() * 10
        # the scan points of the same run: overall, and at the template's vertices (ICT's vertices crowd the mouth
        # and eyes, where tracking is hardest, so a per-vertex mean weighs those more than a per-area one)
        st = np.stack([barycentric_points(V[t], face.triangles, syn.truth_face[0], syn.truth_bary[0]) for t in range(a.frames)])
        es = np.linalg.norm(scan_res.points - st, axis=-1) * 10          # NaN at outliers
        s_true = np.nanmean(es[1:])
        _, j = nearest(res.points[0], syn.scans[0])
        s_at = np.nanmean(es[1:, j][:, inner])
        sem = np.linalg.norm(res.points[0] - V[0][used], axis=-1)[inner].mean() * 10
        rows.append(dict(pair=p, expressions="+".join(SEQUENCES[p % len(SEQUENCES)]), template_vertices=int(inner.sum()),
                         template_true_mm=f"{t_true:.3f}", template_normal_mm=f"{t_norm:.3f}", scan_true_at_template_mm=f"{s_at:.3f}",
                         scan_true_mm=f"{s_true:.3f}",
                         semantic_fit_mm=f"{sem:.2f}", seconds=f"{secs:.0f}"))
        print(rows[-1], flush=True)
    table(rows, list(rows[0].keys()))


if __name__ == "__main__":
    main()
