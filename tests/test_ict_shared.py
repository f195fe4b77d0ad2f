"""Tracking a capture made from the real ICT face model in ../shared (skipped when ../shared is absent)."""
import os

import numpy as np

import warpface
from warpface.settings import InsertionSettings, RBFSettings, TrackSettings


def _ict_capture(shared, tmp_path, frames=5, points=12000, seed=0, expressions=(("mouthSmile_L", 1.0), ("jawOpen", 0.5)),
                 landmark_noise=0.05):
    d = np.load(os.path.join(shared, "data", "ict-face", "ict_face_light.npz"))
    names = [str(s) for s in d["expression_names"]]
    quads = d["face_vertex_indices"].reshape(-1, 4)[: int(d["face_polygon_end"])]
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    rng = np.random.default_rng(seed)
    base = d["neutral"] + np.tensordot(rng.normal(size=10), d["identity_deltas"][:10], axes=1)
    amp = np.sin(np.linspace(0, np.pi, frames)) ** 2
    delta = sum(w * d["expression_deltas"][names.index(k)] for k, w in expressions)
    verts = [base + a * delta for a in amp]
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
        kps.append((v[d["landmarks68"]] + rng.normal(scale=landmark_noise, size=(68, 3))).astype(np.float32))
        truth.append(np.einsum("nk,nkd->nd", bary0, v[tris[tri0]]))
    from support import write_capture as write
    path = str(tmp_path / "ict.usdc")
    write(path, scans, np.stack(kps))
    return path, np.stack(truth)


def test_tracking_the_ict_face_beats_landmarks_alone(shared_dir, tmp_path):
    # the bench's regime: 1 mm landmark noise and scans dense enough for the patches (with 12k points a frame and
    # 0.5 mm noise the lightly smoothed landmarks alone are already better than registered 2 mm-spaced patches)
    path, truth = _ict_capture(shared_dir, tmp_path, points=20000, landmark_noise=0.1)
    cap = warpface.read_capture(path)
    r0 = warpface.track(cap, TrackSettings(device="cpu", insertion=InsertionSettings(iterations=0)))
    r2 = warpface.track(cap, TrackSettings(device="cpu", insertion=InsertionSettings(iterations=2, candidates=2000)))
    e0 = np.linalg.norm(r0.points[1:] - truth[1:], axis=2).mean() * 10
    e2 = np.linalg.norm(r2.points[1:] - truth[1:], axis=2).mean() * 10
    assert r2.iterations[-1].mean_mm < r0.iterations[0].mean_mm
    # the nearest-point error must fall; the true error (which it cannot see) must not get worse
    assert e2 < 1.05 * e0, (e0, e2)
    assert e2 < 2.0


def test_lip_split_engages_on_68_landmarks_and_stays_at_the_mouth(shared_dir, tmp_path):
    # the tracker wires the split in (tests/test_lips.py checks that touching lips part): with the iBUG 68
    # landmarks it changes the motion at the mouth and leaves the face far from it as it was
    path, truth = _ict_capture(shared_dir, tmp_path, frames=4, expressions=(("jawOpen", 1.0),))
    cap = warpface.read_capture(path)
    res = {mm: warpface.track(cap, TrackSettings(device="cpu", rbf=RBFSettings(lip_split_mm=mm),
                                                 insertion=InsertionSettings(iterations=0)))
           for mm in (0.0, 10.0)}
    assert res[10.0].iterations[0].lip_split and not res[0.0].iterations[0].lip_split
    runs = {mm: r.points for mm, r in res.items()}
    moved = np.linalg.norm(runs[10.0] - runs[0.0], axis=2).max(0) * 10           # mm, per point
    dist = np.linalg.norm(truth[0] - cap.keypoints[0][60:68].mean(0), axis=1) * 10
    assert moved[dist < 15].max() > 0.5
    # far away the motion is the same up to the refit's global ripple (0.0001 mm median, 0.012 at the 99th
    # percentile); the surface projection can flip a lone point to another scan sample (one of 9657 moved 0.74 mm)
    far = moved[dist > 60]
    assert np.percentile(far, 99.5) < 0.05 * moved[dist < 15].max() and np.median(far) < 0.01


def test_the_wraps_coverage_term_takes_the_proportions_from_the_scan(shared_dir):
    # ICT's generic head wrapped onto another identity 1.2x its identity deltas (same topology: vertex i belongs on
    # the actor's vertex i). Where the template's proportions are that far off, the scan the template leaves
    # uncovered pulls it into place; where the template already covers the scan, the term changes nothing
    from warpface import FaceMesh, Topology
    from warpface.capture import Capture
    from warpface.template import fit_template
    d = np.load(os.path.join(shared_dir, "data", "ict-face", "ict_face_light.npz"))
    quads = d["face_vertex_indices"].reshape(-1, 4)[: int(d["face_polygon_end"])]
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    used = np.unique(tris)
    remap = np.full(len(d["neutral"]), -1, np.int64)
    remap[used] = np.arange(len(used))
    rng = np.random.default_rng(3)
    actor = d["neutral"] + np.tensordot(rng.normal(size=100) * 1.2, d["identity_deltas"][:100], axes=1)
    area = np.linalg.norm(np.cross(actor[tris[:, 1]] - actor[tris[:, 0]], actor[tris[:, 2]] - actor[tris[:, 0]]), axis=1)
    n = 20000
    tri = rng.choice(len(tris), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    scan = np.einsum("nk,nkd->nd", bary, actor[tris[tri]]).astype(np.float32)
    kp = (actor[d["landmarks68"]] + rng.normal(scale=0.1, size=(68, 3))).astype(np.float32)
    cap = Capture(path="ict", scan_prim="/Capture/scan", keypoints_prim="/Capture/landmarks", times=np.zeros(1),
                  scans=[scan], keypoints=kp[None], keypoint_ids=np.arange(68), meters_per_unit=0.01)
    tmpl = FaceMesh(points=d["neutral"][used].astype(np.float32),
                    landmarks=d["neutral"][d["landmarks68"]].astype(np.float32), ids=np.arange(68),
                    topology=Topology(np.full(len(tris), 3, np.int32), remap[tris].ravel().astype(np.int32)))
    face = used < int(d["face_vertex_end"])
    err = {}
    for c in (0.0, 100.0):
        fitted = fit_template(cap, tmpl, warpface.TemplateSettings(coverage=c), device="cpu")
        err[c] = np.linalg.norm(fitted.points - actor[used], axis=1)[face].mean() * 10
    assert err[100.0] < 0.85 * err[0.0], err


def test_the_detected_chin_is_used_where_the_jaw_opens_and_left_out_where_it_is_wrong(shared_dir, tmp_path):
    """Capture.optional_keypoints (a detector's chin, iBUG 6-10, with --chin auto): with the rest of the contour and
    the inner lip left out, as detection leaves them, nothing else follows a wide-open jaw; the chin's landmarks
    bring the landmark-only deformation nearer the scans and are used, and the run is nearer the truth for it. The
    same landmarks lifted 1 cm off, onto other skin, push the deformation off the scans and are left out.
    """
    import dataclasses
    import re
    path, truth = _ict_capture(shared_dir, tmp_path, expressions=(("jawOpen", 0.8),), landmark_noise=0.1)
    cap = warpface.read_capture(path)
    k = cap.keypoints.copy()
    k[:, list(range(0, 6)) + list(range(11, 17)) + list(range(60, 68))] = np.nan
    cap = dataclasses.replace(cap, keypoints=k, optional_keypoints=np.arange(6, 11))
    s = TrackSettings(device="cpu", insertion=InsertionSettings(iterations=0))
    errors, chosen = {}, {}
    for label, shift in (("true", 0.0), ("wrong", 1.0)):
        moved = k.copy()
        moved[1:, 6:11] += np.float32(shift) * np.array([0.0, -0.6, 0.8], np.float32)
        r = warpface.track(dataclasses.replace(cap, keypoints=moved), s)
        note = next(n for n in r.notes if n.startswith("optional landmarks"))
        chosen[label] = re.match(r"optional landmarks \(ids 6, 7, 8, 9, 10, the detected chin\): (used|left out)",
                                 note).group(1)
        assert np.isin(np.arange(6, 11), r.keypoints.ids).all() == (chosen[label] == "used")
        errors[label] = np.linalg.norm(r.points[1:] - truth[1:], axis=2).mean() * 10
    assert chosen == {"true": "used", "wrong": "left out"}
    assert errors["true"] < 0.8 * errors["wrong"], errors        # the chin is worth having where it is right
