"""Tracking a capture made from the real ICT face model in ../shared (skipped when ../shared is absent)."""
import os

import numpy as np
import pytest

import warpface
from warpface.settings import InsertionSettings, TrackSettings


def _ict_capture(shared, tmp_path, frames=5, points=12000, seed=0):
    d = np.load(os.path.join(shared, "data", "ict-face", "ict_face_light.npz"))
    names = [str(s) for s in d["expression_names"]]
    quads = d["face_vertex_indices"].reshape(-1, 4)[: int(d["face_polygon_end"])]
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    rng = np.random.default_rng(seed)
    base = d["neutral"] + np.tensordot(rng.normal(size=10), d["identity_deltas"][:10], axes=1)
    amp = np.sin(np.linspace(0, np.pi, frames)) ** 2
    verts = [base + a * (d["expression_deltas"][names.index("mouthSmile_L")] + 0.5 * d["expression_deltas"][names.index("jawOpen")])
             for a in amp]
    area = np.linalg.norm(np.cross(base[tris[:, 1]] - base[tris[:, 0]], base[tris[:, 2]] - base[tris[:, 0]]), axis=1)
    scans, kps, truth = [], [], []
    for f, v in enumerate(verts):
        tri = rng.choice(len(tris), size=points, p=area / area.sum())
        r1, r2 = rng.random(points), rng.random(points)
        s = np.sqrt(r1)
        bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
        p = np.einsum("nk,nkd->nd", bary, v[tris[tri]])
        if f == 0:
            tri0, bary0 = tri, bary
        scans.append((p + rng.normal(scale=0.01, size=p.shape)).astype(np.float32))
        kps.append((v[d["landmarks68"]] + rng.normal(scale=0.05, size=(68, 3))).astype(np.float32))
        truth.append(np.einsum("nk,nkd->nd", bary0, v[tris[tri0]]))
    from tests_support_ict import write  # noqa: E402  (tiny writer below, kept apart for clarity)
    path = str(tmp_path / "ict.usdc")
    write(path, scans, np.stack(kps))
    return path, np.stack(truth)


def test_tracking_the_ict_face_beats_landmarks_alone(shared_dir, tmp_path):
    path, truth = _ict_capture(shared_dir, tmp_path)
    cap = warpface.read_capture(path)
    r0 = warpface.track(cap, TrackSettings(device="cpu", insertion=InsertionSettings(iterations=0)))
    r2 = warpface.track(cap, TrackSettings(device="cpu", insertion=InsertionSettings(iterations=2, candidates=2000)))
    e0 = np.linalg.norm(r0.points[1:] - truth[1:], axis=2).mean() * 10
    e2 = np.linalg.norm(r2.points[1:] - truth[1:], axis=2).mean() * 10
    assert r2.iterations[-1]["mean_mm"] < r0.iterations[0]["mean_mm"]
    # the nearest-point error must fall; the true error (which it cannot see) must not get worse
    assert e2 < 1.05 * e0, (e0, e2)
    assert e2 < 2.0
