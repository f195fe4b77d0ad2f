"""Template tracking measured on the ICT face model: a capture of identity A, tracked with identity B's head as the
template (same ICT topology, another shape).

    python benchmarks/bench_template.py [--pairs 2] [--frames 8] [--points 100000]
    python benchmarks/bench_template.py --bench-cases ../shared/bench/public_cases.json [--only NAME] [--seed N]
                                        [--template-lips mesh|normals]

The capture comes from warpface's virtual scanner (the truth of every surface point is known), or with
--bench-cases from the shared bench's simulator (../shared/bench/ictscan.py, imported at run time, never copied):
each case's capture of identity A, tracked with the template of another ICT identity (identity_seed + 50). Scores, in mm over
the non-reference frames and, unless named otherwise, the template's narrow-face vertices (ICT's
`narrow_face_vertex_end`: the face proper; the ring around it, the upper forehead, the temples, under the chin
and the front of the neck, is in the face area). The truth lies on A's whole
surface (a fitted vertex just past the scanned patch's border has its truth there, not clamped to the border):
  template true:   distance from each template vertex to where its fitted surface point really went: the point of
                   A's reference mesh closest to the fitted vertex among the faces that face its way (where the
                   lips or eyelids touch, the plain closest point is as often on the other lip), carried by A's
                   animation;
  template normal: that error's component along A's surface normal;
  template area true / normal: the same, each vertex weighted by its share of the fitted face's area. ICT's
                   vertices crowd the lips and eyes, 370x denser than the cheeks; the scan's points sample the
                   skin uniformly, so this, not the per-vertex mean, is what the tracking goals measure;
  fit offset:      the fitted template's distance to A's reference surface (per vertex, and per area): the fit's
                   residual, which the tracked frames inherit where nothing is seen;
  template seen / unseen true / normal: the per-vertex score split by whether the vertex's truth lies within
                   SEEN_MM of that frame's scan (inside the mouth, under an eyelid and beyond the rig's view, only
                   the deformation's prior moves a vertex);
  template closest true / normal: the same with the plain closest point (a simpler truth);
  face area true / normal, and face seen0 area true / normal: the per-area scores over ICT's whole face area
                   (`face_vertex_end`, the region the bench's scanner samples), and over the part of it whose
                   truth lies within SEEN_MM of the reference frame's scan. The second measures the tracking
                   goals like for like: the bench scores the reference scan's points, which sample that
                   part uniformly per area. With it: the landmark-tps reference (the fitted template carried by
                   scipy's thin-plate RBF of the key points, as run_cases's landmark-tps) and its ratio, and the
                   nearest-point figure (template vertex to scan) beside its sampling floor (truth to scan);
  scan true:       the same for the tracked scan points (the ordinary `warpface usd` output of the same run), over
                   all of them and at the scan points nearest the template's vertices;
  stretched edges: the face area's template edges longer than STRETCH (3) times their reference length, in the
                   frame with the most (a web across the opening mouth where a vertex went with the other lip),
                   beside the same count on A's own mesh (truth stretched edges: the lips' real stretch);
  semantic fit:    distance from the fitted template vertex to A's vertex with the same index (how well the fit
                   put each vertex on its anatomical counterpart; not a tracking error).
"""
import argparse
import os
import sys
import time

import numpy as np
import trimesh

sys.path.insert(0, os.path.dirname(__file__))
from _common import table  # noqa: E402
from bench_landmarks import NPZ, SEQUENCES, ICTFace  # noqa: E402

from warpface import FaceMesh, Topology  # noqa: E402
from warpface.capture import Capture  # noqa: E402
from warpface.nearest import nearest  # noqa: E402
from warpface.render import MeshCaster  # noqa: E402
from warpface.settings import TEMPLATE_FITS, RBFSettings, ScannerSettings, TemplateSettings, TrackSettings  # noqa: E402
from warpface.synth import barycentric_points, synthesize  # noqa: E402
from warpface.template import track_template  # noqa: E402


def _same_side_closest(verts, tris, queries, normals, k=48, reach=None, closest_face=None):
    """Closest point of A's mesh (verts (V, 3), tris (F, 3)) to each query (Q, 3) among the faces whose normal
    agrees with the query's normals (Q, 3): (face (Q,), bary (Q, 2) of the first two corners, Warp's convention).
    Where the lips or eyelids touch, the plain closest point is as often on the facing surface as on the vertex's
    own. Falls back to the plain closest face where none of the k nearest agrees, or (with reach, in the queries'
    units) where the nearest agreeing one is further than reach beyond it: a surface that close is not a contact's
    other side, and the vertex's normal is what is off (at the template's border, its fan of long triangles).
    closest_face: (Q,) each query's exact closest face (a BVH query), added to the candidates: the k nearest
    centroids miss it where A's triangles are long (under the chin, 10 mm across).
    """
    from scipy.spatial import cKDTree
    corners = verts[tris]
    fn = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    _, cand = cKDTree(corners.mean(1)).query(queries, k=k)
    if closest_face is not None:
        exact = np.asarray(closest_face, np.int64)
        cand = np.concatenate([cand, np.where(exact >= 0, exact, cand[:, 0])[:, None]], axis=1)
        k += 1
    q = np.repeat(queries, k, axis=0)
    cp = trimesh.triangles.closest_point(corners[cand.ravel()], q)
    dist = np.linalg.norm(cp - q, axis=1).reshape(-1, k)
    agree = (fn[cand] * normals[:, None]).sum(-1) > 0
    same = np.where(agree, dist, np.inf).argmin(1)
    ok = agree.any(1)
    if reach is not None:
        ok &= dist[np.arange(len(queries)), same] <= dist.min(1) + reach
    pick = np.where(ok, same, dist.argmin(1))
    face = cand[np.arange(len(queries)), pick]
    bary = trimesh.triangles.points_to_barycentric(corners[face], cp.reshape(-1, k, 3)[np.arange(len(queries)), pick])
    return face, bary[:, :2]


SEEN_MM = 1.0
SAME_SIDE_REACH_MM = 2.0
STRETCH = 3.0


def _stretched_edges(res, verts, template_index, face_end) -> dict:
    """A web across the opening mouth: the template's face edges stretched past STRETCH x their reference length,
    in the frame with the most, beside the same edges of A's own mesh (ICT's vertices of the same index).
    """
    tri_t = np.asarray(res.topology.triangles(), np.int64)
    e = np.unique(np.sort(np.concatenate([tri_t[:, [0, 1]], tri_t[:, [1, 2]], tri_t[:, [2, 0]]]), axis=1), axis=0)
    e = e[(template_index[e] < face_end).all(1)]
    out = {}
    for key, X in (("stretched_edges", res.points), ("truth_stretched_edges", verts[:, template_index])):
        length = np.linalg.norm(X[:, e[:, 0]] - X[:, e[:, 1]], axis=-1)
        out[key] = int((length[1:] > STRETCH * np.maximum(length[:1], 1e-12)).sum(1).max())
    return out


def _seen_split(truth, inner, dt, dn, scans, device) -> dict:
    """The template's error split by what the capture saw: an unseen vertex (inside the closed mouth, under the
    eyelid, beyond the rig's view) moves by the prior alone; the scan points, which the tracking goals score, are
    all seen by definition.
    """
    seen = np.stack([nearest(truth[t][inner], scans[t], device=device)[0] * 10 <= SEEN_MM
                     for t in range(1, len(truth))])
    return dict(seen_share=f"{seen.mean():.3f}", template_seen_true_mm=f"{dt[seen].mean() * 10:.3f}",
                template_seen_normal_mm=f"{dn[seen].mean() * 10:.3f}",
                template_unseen_true_mm=f"{dt[~seen].mean() * 10:.3f}",
                template_unseen_normal_mm=f"{dn[~seen].mean() * 10:.3f}")


def _score(res, scan_res, verts, tris, template_index, narrow, scan_truth, scan_rows, device, scans=None,
           face_end=None, tps=None):
    """Template and scan scores (mm): verts (T, V, 3) of identity A on triangles tris (F, 3), its whole surface (a
    fitted vertex just past the scanned patch's border has its truth on the neck, not clamped to the border);
    template_index (V',) the ICT index of each template vertex; scan_truth (T, n, 3) where scan rows scan_rows (n,) really went.
    The template is scored on the narrow face (template_index < narrow) and, with face_end, also on ICT's whole
    face area (template_index < face_end, the region the bench's scanner samples), there per area over all of it
    and over the part the reference frame's scan sees (the domain of the scan points' own score).
    scans: T arrays (n_t, 3), the capture; with them the template is also scored where the capture saw it: at
    (frame, vertex) pairs whose same-side truth lies within SEEN_MM of that frame's scan.
    tps: (T, V', 3) the landmark-only reference (the fitted template carried by a thin-plate RBF of the key
    points), scored per area on the same regions against the same truth.
    """
    frames = len(verts)
    mesh = trimesh.Trimesh(res.points[0].astype(np.float64), res.topology.triangles(), process=False)
    vn = mesh.vertex_normals
    # each vertex's share of the fitted face's area: the per-area mean is what the scan's uniform samples measure
    vertex_area = np.zeros(len(vn))
    np.add.at(vertex_area, mesh.faces.ravel(), np.repeat(mesh.area_faces / 3.0, 3))
    inner = template_index < narrow
    area = vertex_area[inner] / vertex_area[inner].sum()
    out = dict(template_vertices=int(inner.sum()))
    plain = MeshCaster(verts[0], tris, device=device).closest(res.points[0])
    for name, (f0, b0) in (("", _same_side_closest(verts[0], tris, res.points[0].astype(np.float64), vn,
                                                        reach=SAME_SIDE_REACH_MM / 10.0, closest_face=plain[0])),
                           ("closest_", plain)):
        truth = np.stack([barycentric_points(verts[t], tris, f0, b0) for t in range(frames)])
        normals = np.cross(*(verts[:, tris[f0, k]] - verts[:, tris[f0, 2]] for k in (0, 1)))
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        d_all = res.points[1:] - truth[1:]
        dt_all = np.linalg.norm(d_all, axis=-1)                  # (T - 1, V) true error, stage units
        dn_all = np.abs((d_all * normals[1:]).sum(-1))           # its component along A's normal
        dt, dn = dt_all[:, inner], dn_all[:, inner]
        out[f"template_{name}true_mm"] = f"{dt.mean() * 10:.3f}"
        out[f"template_{name}normal_mm"] = f"{dn.mean() * 10:.3f}"
        if name == "":
            # the fitted template's own distance to A's reference surface: the fit's residual, which every frame
            # inherits where the capture cannot see the template's surface (nostrils, eye corners, inner lips)
            off = np.linalg.norm(res.points[0, inner] - truth[0, inner], axis=-1) * 10
            out["fit_offset_mm"] = f"{off.mean():.3f}"
            out["fit_offset_area_mm"] = f"{(off * area).sum():.3f}"
            out["template_area_true_mm"] = f"{(dt * area).sum(1).mean() * 10:.3f}"
            out["template_area_normal_mm"] = f"{(dn * area).sum(1).mean() * 10:.3f}"
        if name == "" and face_end is not None:
            # the bench scores the scan points, sampled per area over the face area where the reference frame's
            # scan sees it; the template over the same region and weighting is its like-for-like score
            regions = [("face", template_index < face_end)]
            if scans is not None:
                seen0 = nearest(truth[0], scans[0], device=device)[0] * 10 <= SEEN_MM
                regions.append(("face_seen0", (template_index < face_end) & seen0))
            for rname, m in regions:
                w = vertex_area[m] / vertex_area[m].sum()
                out[f"{rname}_vertices"] = int(m.sum())
                true_mm = (dt_all[:, m] * w).sum(1).mean() * 10
                out[f"{rname}_area_true_mm"] = f"{true_mm:.3f}"
                out[f"{rname}_area_normal_mm"] = f"{(dn_all[:, m] * w).sum(1).mean() * 10:.3f}"
                if rname == "face_seen0":
                    # the nearest-point figure and its sampling floor (the true surface point's distance to the
                    # same scan), as the tracking goals measure them on the scan points
                    near, floor = (np.stack([nearest(P[t][m], scans[t], device=device)[0] for t in range(1, frames)])
                                   for P in (res.points, truth))
                    out["face_seen0_nearest_mm"] = f"{(near * w).sum(1).mean() * 10:.3f}"
                    out["face_seen0_nearest_floor_mm"] = f"{(floor * w).sum(1).mean() * 10:.3f}"
                if tps is not None:
                    tps_mm = (np.linalg.norm(tps[1:, m] - truth[1:, m], axis=-1) * w).sum(1).mean() * 10
                    out[f"{rname}_tps_area_true_mm"] = f"{tps_mm:.3f}"
                    out[f"{rname}_tps_ratio"] = f"{tps_mm / true_mm:.1f}"
        if name == "" and scans is not None:
            out.update(_seen_split(truth, inner, dt, dn, scans, device))
    if face_end is not None:
        out.update(_stretched_edges(res, verts, template_index, face_end))
    es = np.full(scan_res.points.shape[:2], np.nan)
    es[:, scan_rows] = np.linalg.norm(scan_res.points[:, scan_rows] - scan_truth, axis=-1) * 10   # NaN at outliers
    _, j = nearest(res.points[0], scan_res.points[0])
    # ICT's vertices crowd the mouth and eyes, where tracking is hardest, so a per-vertex mean weighs those more
    # than the scan's per-area one: the scan is also scored at the points nearest the template's vertices
    return dict(**out, scan_true_at_template_mm=f"{np.nanmean(es[1:, j][:, inner]):.3f}",
                scan_true_mm=f"{np.nanmean(es[1:]):.3f}")


def _placement(points, verts, template_index, face_end, narrow, template=None, keypoints=None) -> dict:
    """Placement against the truth per vertex (template and actor share ICT's topology, so template vertex i is
    actor vertex template_index[i]): points (T, V', 3) of the result, verts (T, V, 3) of the actor, mm over the
    face area's vertices (and the narrow face's): at the reference frame (frame 0), over the other frames, and of
    the motion alone (each vertex's displacement from the reference against the truth's). With template (V', 3)
    and keypoints (L, 3) at the reference: the landmark-TPS placement reference (the template warped by scipy's
    thin-plate RBF of its landmarks onto the key points, template = (points, landmarks)).
    """
    truth = verts[:, template_index].astype(np.float64)
    face, inner = template_index < face_end, template_index < narrow
    e = np.linalg.norm(points - truth, axis=-1) * 10
    m = np.linalg.norm((points[1:] - points[:1]) - (truth[1:] - truth[:1]), axis=-1) * 10
    out = dict(placement_ref_mm=f"{e[0, face].mean():.3f}", placement_ref_narrow_mm=f"{e[0, inner].mean():.3f}",
               placement_frames_mm=f"{e[1:, face].mean():.3f}" if len(e) > 1 else "",
               motion_mm=f"{m[:, face].mean():.3f}" if len(m) else "")
    if template is not None:
        from scipy.interpolate import RBFInterpolator
        p0, l0 = (np.asarray(a, np.float64) for a in template)
        warped = p0 + RBFInterpolator(l0, np.asarray(keypoints, np.float64) - l0, kernel="thin_plate_spline",
                                      degree=1)(p0)
        out["tps_placement_ref_mm"] = f"{(np.linalg.norm(warped - truth[0], axis=-1) * 10)[face].mean():.3f}"
    return out


def _landmark_tps(points, keypoints):
    """The run_cases landmark-tps reference applied to the fitted template: points (V, 3) at the reference frame
    (frame 0), keypoints (T, K, 3); scipy's thin-plate RBF with an affine term per frame. Returns (T, V, 3).
    """
    from scipy.interpolate import RBFInterpolator
    k0 = keypoints[0].astype(np.float64)
    p0 = points.astype(np.float64)
    return np.stack([p0 + RBFInterpolator(k0, k.astype(np.float64) - k0, kernel="thin_plate_spline", degree=1)(p0)
                     for k in keypoints])


def _settings(a) -> TrackSettings:
    rbf = RBFSettings() if a.lip_split_mm is None else RBFSettings(lip_split_mm=a.lip_split_mm)
    return TrackSettings(device=a.device, rbf=rbf, seed=a.seed)


def bench_cases(a):
    """Template tracking on the shared bench's captures (its simulator and cases, used at run time); the cases
    may be the shared bench's file or benchmarks/template_cases.json (same fields, plus "set": tune | holdout).
    """
    import json
    bench = os.path.dirname(os.path.abspath(a.bench_cases))
    if not os.path.exists(os.path.join(bench, "ictscan.py")):     # cases of our own: the simulator is the shared one
        bench = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "bench")
    sys.path.insert(0, bench)
    import ictscan  # the shared bench's simulator, not part of warpface
    model = ictscan.ICTFace(os.path.join(bench, "..", "data", "ict-face", "ict_face_light.npz"))
    narrow = int(np.load(NPZ)["narrow_face_vertex_end"])
    face_end = int(np.load(NPZ)["face_vertex_end"])
    rows = []
    for case in json.load(open(a.bench_cases)):
        if a.only and case["name"] not in a.only or a.set and case.get("set", "tune") != a.set:
            continue
        case = {k: v for k, v in case.items() if k != "set"}
        spec = ictscan.Spec(**({**case, "frames": 1} if a.fit_only else case))
        capd = ictscan.make_capture(model, spec)
        tris = capd["tris"]
        used = np.unique(tris)
        remap = -np.ones(len(model.neutral), np.int64)
        remap[used] = np.arange(len(used))
        if a.template_identity == "generic":
            B = model.neutral                      # ICT's generic (neutral-identity) head, as a studio's base mesh
        else:
            idB = np.random.default_rng(10_000 + spec.identity_seed + 50).normal(size=100) * spec.identity_scale
            B = model.shape(idB, {})
        template = FaceMesh(points=B[used].astype(np.float32), landmarks=B[model.landmarks].astype(np.float32),
                            ids=np.arange(68), topology=Topology(np.full(len(tris), 3, np.int32),
                                                                 remap[tris].ravel().astype(np.int32)))
        T = len(capd["scans"])
        keypoints, ids = np.stack(capd["landmarks"]), np.arange(68)
        if a.markers:
            # markers painted on the ring around the face proper (forehead, temples, chin, neck), seen with the
            # landmarks' noise in every frame; the template carries them at the same vertices (ids from 100 up)
            ring = np.flatnonzero((used < face_end) & (used >= narrow))
            mv = used[np.random.default_rng(spec.identity_seed).choice(ring, a.markers, replace=False)]
            noise = np.random.default_rng(spec.seed + 1).normal(scale=spec.landmark_noise_cm, size=(T, a.markers, 3))
            keypoints = np.concatenate([keypoints, capd["verts"][:, mv] + noise], axis=1).astype(np.float32)
            ids = np.r_[ids, 100 + np.arange(a.markers)]
            template = FaceMesh(points=template.points, landmarks=np.r_[template.landmarks, B[mv]].astype(np.float32),
                                ids=ids, topology=template.topology)
        cap = Capture(path=case["name"], scan_prim="/Capture/scan", keypoints_prim="/Capture/landmarks",
                      times=np.arange(T, dtype=np.float64), scans=capd["scans"], keypoints=keypoints,
                      keypoint_ids=ids, meters_per_unit=0.01)
        verts = capd["verts"].astype(np.float64)
        t0 = time.perf_counter()
        ts = TemplateSettings(lips=a.template_lips, fit=a.template_fit, coverage=a.template_coverage)
        if a.fit_only:
            from warpface.template import fit_template
            fitted = fit_template(cap, template, ts, device=a.device, seed=a.seed)
            row = dict(case=case["name"], fit=a.template_fit, **_placement(
                fitted.points[None], verts, used, face_end, narrow, (template.points, template.landmarks),
                cap.keypoints[0]), seconds=f"{time.perf_counter() - t0:.0f}")
            rows.append(row)
            print(row, flush=True)
            continue
        res, scan_res = track_template(cap, template, _settings(a), ts)
        secs = time.perf_counter() - t0
        # the truth lies on A's whole surface: the template's border may sit past the scanned patch's
        row = dict(case=case["name"], fit=a.template_fit,
                   **_placement(res.points.astype(np.float64), verts, used, face_end, narrow,
                                (template.points, template.landmarks), cap.keypoints[0]),
                   **_score(res, scan_res, verts, model.tris, used, narrow,
                                               capd["truth"], capd["ref_index"], a.device, scans=capd["scans"],
                                               face_end=face_end, tps=_landmark_tps(res.points[0], cap.keypoints)),
                   semantic_fit_mm=f"{np.linalg.norm(res.points[0] - capd['verts'][0][used], axis=-1)[used < narrow].mean() * 10:.2f}",
                   seconds=f"{secs:.0f}")
        rows.append(row)
        print(row, flush=True)
    table(rows, list(rows[0].keys()))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--landmark-noise-mm", type=float, default=1.0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--lip-split-mm", type=float, default=None, help="RBFSettings.lip_split_mm (default: the default)")
    ap.add_argument("--seed", type=int, default=0, help="TrackSettings.seed (the candidates' draw)")
    ap.add_argument("--template-lips", choices=("mesh", "normals"), default="mesh", help="TemplateSettings.lips")
    ap.add_argument("--bench-cases", metavar="CASES.json", help="captures from the shared bench's simulator instead")
    ap.add_argument("--only", action="append", help="with --bench-cases: only this case (repeatable)")
    ap.add_argument("--set", choices=("tune", "holdout"), help="with --bench-cases: only the cases of this set")
    ap.add_argument("--template-fit", choices=TEMPLATE_FITS, default="wrap", help="TemplateSettings.fit")
    ap.add_argument("--template-coverage", type=float, default=TemplateSettings().coverage,
                    help="TemplateSettings.coverage (0: the wrap without the scan's side of the matching)")
    ap.add_argument("--template-identity", choices=("other", "generic"), default="other",
                    help="with --bench-cases: the template is another ICT identity (identity_seed + 50) or ICT's "
                         "generic neutral head")
    ap.add_argument("--markers", type=int, default=0, help="with --bench-cases: also this many markers on the ring "
                    "around the face proper, in the capture and on the template (ids from 100 up)")
    ap.add_argument("--fit-only", action="store_true", help="with --bench-cases: only place the template on the "
                    "reference frame and score the placement")
    a = ap.parse_args()
    if a.bench_cases:
        return bench_cases(a)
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
        template = FaceMesh(points=B[used], landmarks=B[face.landmarks], ids=np.arange(68),
                            topology=Topology(np.full(len(face_tris), 3, np.int32),
                                              remap[face_tris].ravel().astype(np.int32)))
        t0 = time.perf_counter()
        res, scan_res = track_template(cap, template, _settings(a), TemplateSettings(lips=a.template_lips))
        secs = time.perf_counter() - t0
        st = np.stack([barycentric_points(V[t], face.triangles, syn.truth_face[0], syn.truth_bary[0]) for t in range(a.frames)])
        rows_ok = np.flatnonzero(np.isfinite(st[0]).all(1))          # outliers have no truth
        sem = np.linalg.norm(res.points[0] - V[0][used], axis=-1)[used < narrow].mean() * 10
        rows.append(dict(pair=p, expressions="+".join(SEQUENCES[p % len(SEQUENCES)]),
                         **_score(res, scan_res, V.astype(np.float64), face.triangles, used, narrow, st[:, rows_ok], rows_ok,
                                  a.device, scans=syn.scans, face_end=int(face.d["face_vertex_end"])),
                         semantic_fit_mm=f"{sem:.2f}", seconds=f"{secs:.0f}"))
        print(rows[-1], flush=True)
    table(rows, list(rows[0].keys()))


if __name__ == "__main__":
    main()
