"""Tracking a template mesh (its own topology, UVs and landmarks) instead of the scan points."""
import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from pxr import Usd, UsdGeom, Vt
from support import usd_validation_errors, write_face


def _template_file(path, sample, n=28):
    """A coarser grid over a slightly different face (wider, flatter nose): the 'artist's head', with UVs."""
    uv, counts, idx = sample.grid_mesh(n)
    P = sample.surface(uv[:, 0], uv[:, 1]) * np.array([1.06, 0.97, 1.0]) - np.array([0.0, 0.0, 0.3])
    L = sample.surface(sample.KEYPOINT_UV[:, 0], sample.KEYPOINT_UV[:, 1]) * np.array([1.06, 0.97, 1.0]) - np.array([0, 0, 0.3])
    write_face(path, P, counts, idx, L, np.arange(len(L)), uv=0.5 * (uv + 1))
    return uv


def _template_truth(sample, truth_cap, res, T):
    """Where each fitted template vertex really went: the surface point it sits on at the reference (closest of a
    dense (u, v) sampling of the reference face), followed through the frames. Returns (T, V, 3).
    """
    ts = np.linspace(0, 1, T)

    def face(u, v, f):
        R, t = sample._pose(ts[f])
        return sample.surface(u, v, *truth_cap["weights"][f]) @ R.T + t

    g = np.linspace(-1, 1, 500)
    gu, gv = (a.ravel() for a in np.meshgrid(g, g))
    from warpface.nearest import nearest
    _, j = nearest(res.points[0], face(gu, gv, 0).astype(np.float32))
    return np.stack([face(gu[j], gv[j], f) for f in range(T)]), face


def _inner(uv):
    return (uv[:, 0] ** 2 / 0.9 + uv[:, 1] ** 2) < 0.6     # away from the open border


def _case(sample, tmp_path, frames, seed):
    """(capture, its truth dict, the template's grid uv (V, 2), the template as read_target gives it)."""
    import warpface
    from warpface.usd import read_target
    cap_path = str(tmp_path / "cap.usdc")
    truth_cap = sample.build_capture(points=12000, frames=frames, seed=seed)
    sample.write_capture(cap_path, truth_cap)
    uv = _template_file(str(tmp_path / "head.usda"), sample)
    return warpface.read_capture(cap_path), truth_cap, uv, read_target(str(tmp_path / "head.usda"))


def test_template_follows_the_face(sample, tmp_path, device):
    from warpface.settings import InsertionSettings, TrackSettings
    from warpface.template import track_template
    cap, truth_cap, uv, tmpl = _case(sample, tmp_path, 5, 4)
    res, scan_res = track_template(cap, tmpl, TrackSettings(device=device, insertion=InsertionSettings(iterations=2, candidates=1000)))
    T = cap.frames
    assert res.points.shape == (T, len(uv), 3) and res.topology.counts.shape[0] == len(tmpl.topology.counts)
    truth, face = _template_truth(sample, truth_cap, res, T)
    inner = _inner(uv)
    true_err = np.linalg.norm(res.points - truth, axis=2)[1:, inner].mean() * 10
    n0 = truth_cap["truth"].shape[1]     # the scan's outliers come last and have no truth
    scan_err = np.linalg.norm(scan_res.points[:, :n0] - truth_cap["truth"], axis=2)[1:].mean() * 10
    # ...and where that point really went: the template tracks as well as the scan points do
    assert true_err < max(1.3 * scan_err, 0.6), (true_err, scan_err)
    nominal = np.stack([face(uv[:, 0], uv[:, 1], 0)])[0]
    fit_err = np.linalg.norm(res.points[0] - nominal, axis=1)[inner].mean() * 10
    assert fit_err < 4.0, fit_err                              # mm: fitted onto the reference scan near its (u, v)
    # and it lies on the scans as closely as the tracked scan points do
    assert res.error[1:, inner].mean() < 1.3 * scan_res.error[1:].mean()


def test_template_conform_closes_the_gap_to_every_frame(sample, tmp_path, device):
    import warpface
    from warpface.settings import TrackSettings
    from warpface.template import track_template
    cap, truth_cap, uv, tmpl = _case(sample, tmp_path, 4, 5)
    inner = _inner(uv)
    out = {}
    for mm in (0.0, 4.0):
        # landmarks only: the carried template is then visibly off the scans between key points
        res, _ = track_template(cap, tmpl, TrackSettings(device=device, surface_projection=False,
                                                         insertion=warpface.InsertionSettings(iterations=0)),
                                warpface.TemplateSettings(conform_mm=mm))
        truth, _ = _template_truth(sample, truth_cap, res, cap.frames)
        out[mm] = (res.error[1:, inner].mean(), np.linalg.norm(res.points - truth, axis=2)[1:, inner].mean())
    # nearer every frame's scan (down to the samples' spacing) and nearer the truth: the moves are along the normals
    assert out[4.0][0] < 0.95 * out[0.0][0], out
    assert out[4.0][1] < 0.9 * out[0.0][1], out


def test_template_cli_output_and_errors(sample, small_capture, tmp_path):
    cap, _ = small_capture
    _template_file(str(tmp_path / "head.usda"), sample)
    out = str(tmp_path / "t.usdc")
    p = subprocess.run([sys.executable, "-m", "warpface", "usd", cap, out, "--template", str(tmp_path / "head.usda"),
                        "--iterations", "0", "--include-scan", "--device", "cpu", "--quiet"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert usd_validation_errors(out) == []
    st = Usd.Stage.Open(out)
    face = UsdGeom.Mesh(st.GetPrimAtPath("/Tracked/face"))
    assert face.GetFaceVertexCountsAttr().GetNumTimeSamples() == 0
    assert UsdGeom.PrimvarsAPI(face.GetPrim()).GetPrimvar("st").HasAuthoredValue()
    assert face.GetPointsAttr().GetNumTimeSamples() == 6 and face.GetNormalsAttr().GetNumTimeSamples() == 6
    scan = st.GetPrimAtPath("/Tracked/scan")
    assert scan and scan.IsA(UsdGeom.Points) and UsdGeom.Points(scan).GetPointsAttr().GetNumTimeSamples() == 6
    p = subprocess.run([sys.executable, "-m", "warpface", "check", out], capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
    # a template whose landmark ids do not match
    bad = str(tmp_path / "bad.usda")
    _template_file(bad, sample)
    s = Usd.Stage.Open(bad)
    UsdGeom.Points(s.GetPrimAtPath("/Head/landmarks")).GetIdsAttr().Set(Vt.Int64Array.FromNumpy(np.arange(100, 130, dtype=np.int64)))
    s.GetRootLayer().Save()
    p = subprocess.run([sys.executable, "-m", "warpface", "usd", cap, str(tmp_path / "x.usdc"), "--template", bad, "--quiet"],
                       capture_output=True, text=True)
    assert p.returncode == 1 and "ids match only 0" in p.stderr and "Traceback" not in p.stderr


def _grid_sheet(height):
    """A 9 x 9 vertex sheet over [-2, 2]^2 at z = height: (xy (81, 2), vertices (81, 3), triangles (128, 3))."""
    g = np.stack(np.meshgrid(np.linspace(-2, 2, 9), np.linspace(-2, 2, 9)), -1).reshape(-1, 2)
    tris = np.array([[i * 9 + j, i * 9 + j + 1, (i + 1) * 9 + j] for i in range(8) for j in range(8)] +
                    [[i * 9 + j + 1, (i + 1) * 9 + j + 1, (i + 1) * 9 + j] for i in range(8) for j in range(8)])
    return g, np.c_[g, np.full(len(g), height)], tris


def test_conform_reach_floor_pulls_in_a_patch_beyond_the_default(device):
    # a grid sheet 1.5 units above a densely sampled plane: beyond the default 8 spacings, within min_reach
    from warpface.template import conform
    _, sheet, tris = _grid_sheet(1.5)
    rng = np.random.default_rng(0)
    scan = np.c_[rng.uniform(-3, 3, (40000, 2)), np.zeros(40000)].astype(np.float32)
    stays = conform(sheet, tris, scan, device=device)
    pulled = conform(sheet, tris, scan, device=device, min_reach=2.0)
    assert np.allclose(stays[:, 2], 1.5)
    assert np.abs(pulled[:, 2]).max() < 0.05


def test_conform_ignores_stray_scan_points(device):
    # a sheet over a plane that the scan covers on its left half only, with a few stray points floating above the
    # right half: the strays must not decide where the right half goes (they have no surface, so no real normal)
    from warpface.template import conform
    g, sheet, tris = _grid_sheet(0.3)
    rng = np.random.default_rng(1)
    plane = np.c_[rng.uniform(-3, 0, (20000, 2)), np.zeros(20000)].astype(np.float32)
    strays = np.c_[g[g[:, 0] > 0.4] + 0.1, np.full((g[:, 0] > 0.4).sum(), 0.5)].astype(np.float32)
    clean = conform(sheet, tris, plane, device=device, min_reach=2.0)
    noisy = conform(sheet, tris, np.concatenate([plane, strays]), device=device, min_reach=2.0)
    assert np.abs(clean[g[:, 0] < -0.1, 2]).max() < 0.05          # the covered half lands on the plane
    assert np.abs(noisy - clean).max() < 1e-4


def test_template_lips_setting_chooses_the_mesh_rule(monkeypatch):
    # the template fit labels each vertex's lip along the template's mesh unless told to use normals
    import types

    from support import crossed_lips

    import warpface.template as tm
    from warpface.geometry import Topology
    from warpface.scene import FaceMesh
    from warpface.settings import TemplateSettings
    P, tris, lm, ids, truth = crossed_lips()
    monkeypatch.setattr(tm, "fit_to_scan", lambda points, *a, **k: np.asarray(points, np.float64))
    monkeypatch.setattr(tm, "conform", lambda points, *a, **k: np.asarray(points, np.float64))
    cap = types.SimpleNamespace(keypoints=lm[None].astype(np.float32), keypoint_ids=ids, reference=0, path="c",
                                scans=[P.astype(np.float32)], mm_per_unit=10.0, frames=1, optional_keypoints=None)
    template = FaceMesh(points=P, landmarks=lm, ids=ids, topology=Topology(np.full(len(tris), 3, np.int32),
                                                                          tris.ravel().astype(np.int32)))
    for rule in ("mesh", "normals"):
        fitted = tm.fit_template(cap, template, TemplateSettings(lips=rule), device="cpu")
        if rule == "mesh":
            inner = np.abs(P[:, 0]) < 1.9
            assert (fitted.lips[inner] == truth[inner]).all()
        else:
            assert fitted.lips is None
    with pytest.raises(ValueError):
        TemplateSettings(lips="position")


def test_the_wrap_puts_each_vertex_on_its_counterpart(sample, tmp_path, device):
    # the template is the face 6 % wider and 3 % shorter: vertex (u, v) belongs on the capture's surface(u, v). The
    # wrap keeps each vertex's local map close to its neighbours', so it lands there; the tracker's own fit only
    # needs the scan nearby, so between the landmarks its vertices slide
    import warpface
    from warpface.template import fit_template
    cap, _, uv, tmpl = _case(sample, tmp_path, 2, 6)
    nominal = sample.surface(uv[:, 0], uv[:, 1])
    inner = _inner(uv)
    err = {}
    for fit in ("wrap", "track", "landmarks"):
        fitted = fit_template(cap, tmpl, warpface.TemplateSettings(fit=fit), device=device)
        err[fit] = np.linalg.norm(fitted.points - nominal, axis=1)[inner].mean() * 10
        assert np.abs(fitted.normals).sum(1).min() > 0.9                 # a valid fitted mesh, normals unit
    assert err["wrap"] < 0.7 * err["track"] and err["wrap"] < 1.0, err
    # this template covers the whole scan once wrapped: the coverage term finds nothing uncovered to pull
    # (tests/test_ict_shared.py has a template that does not)
    covered = fit_template(cap, tmpl, warpface.TemplateSettings(fit="wrap", coverage=100.0), device=device)
    plain = fit_template(cap, tmpl, warpface.TemplateSettings(fit="wrap"), device=device)
    assert np.array_equal(covered.points, plain.points)
    # the landmarks alone: a thin-plate map with an affine term takes up the affine difference of proportions, so
    # it places the vertices too, without looking at the scan (then closes the gap along the normals)
    assert err["landmarks"] < 0.7 * err["track"] and err["landmarks"] < 1.0, err
    # a landmark hidden at the reference frame is left out of that fit, not spread over the mesh as NaN
    kp = cap.keypoints.copy()
    kp[cap.reference, 0] = np.nan
    hidden = fit_template(dataclasses.replace(cap, keypoints=kp), tmpl, warpface.TemplateSettings(fit="landmarks"),
                          device=device)
    assert np.isfinite(hidden.points).all()
    kp[cap.reference, 3:] = np.nan                              # three left: a one-line error, not a singular fit
    with pytest.raises(warpface.WarpfaceError, match="at least 4 landmarks seen"):
        fit_template(dataclasses.replace(cap, keypoints=kp), tmpl, warpface.TemplateSettings(fit="landmarks"),
                     device=device)


def test_held_landmarks_keep_their_pull_and_the_mouth_fades(sample, tmp_path, device):
    # the wrap's landmark weight falls with its stiffness, except for held landmarks: at the end those sit closer
    # to their targets. With iBUG ids every landmark but the mouth's is held; another numbering holds none
    from warpface.template import held_landmarks
    from warpface.wrap import surface_landmarks, wrap_to_scan
    ids = np.arange(68)
    held = held_landmarks(ids)
    assert held[:48].all() and not held[48:].any()
    assert held_landmarks(np.arange(100, 167)) is None
    # iBUG's 68 (or its inner 51) with markers numbered from 68 up: the markers are held too
    marked = held_landmarks(np.r_[np.arange(68), 68, 69, 500])
    assert marked[:48].all() and not marked[48:68].any() and marked[68:].all()
    inner = held_landmarks(np.r_[np.arange(17, 68), 1000])
    assert inner[:31].all() and not inner[31:51].any() and inner[51]
    assert held_landmarks(np.r_[np.arange(20, 68), 1000]) is None        # not iBUG's inner 51: another numbering
    cap, _, _, tmpl = _case(sample, tmp_path, 2, 7)
    pos = {int(i): k for k, i in enumerate(cap.keypoint_ids)}
    shared = [k for k, i in enumerate(tmpl.ids) if int(i) in pos]
    tl = tmpl.landmarks[shared].astype(np.float64)
    ck = cap.keypoints[cap.reference][[pos[int(tmpl.ids[k])] for k in shared]].astype(np.float64)
    tri = tmpl.topology.triangles()
    corners, bary = surface_landmarks(tmpl.points, tri, tl, device=device)
    miss = {}
    for name, h in (("faded", None), ("held", np.ones(len(tl), bool))):
        w = wrap_to_scan(tmpl.points, tri, tl, ck, cap.scans[cap.reference], device=device, held=h, coverage=0.0,
                         stiffness=(100.0, 10.0, 1.5), iterations=2)
        miss[name] = np.linalg.norm((bary[:, :, None] * w[corners]).sum(1) - ck, axis=1).mean()
    assert miss["held"] < 0.2 * miss["faded"], miss


def test_optional_key_points_place_nothing(sample, tmp_path):
    # a detected chin (Capture.optional_keypoints) is the tracker's to use where the scans' motion says it helps;
    # the placement, from one frame, leaves such key points out: moved far off, they change nothing, and the fit is
    # the one of a capture without them
    from warpface.settings import TemplateSettings
    from warpface.template import fit_template
    cap, _, _, tmpl = _case(sample, tmp_path, 2, 5)
    opt = cap.keypoint_ids[:3]
    moved = cap.keypoints.copy()
    moved[:, :3] += np.float32(2.0)
    s = TemplateSettings(fit="landmarks")
    with_opt = fit_template(dataclasses.replace(cap, keypoints=moved, optional_keypoints=opt), tmpl, s, device="cpu")
    without = fit_template(dataclasses.replace(cap, keypoints=cap.keypoints[:, 3:], keypoint_ids=cap.keypoint_ids[3:]),
                           tmpl, s, device="cpu")
    np.testing.assert_array_equal(with_opt.points, without.points)
    used = fit_template(dataclasses.replace(cap, keypoints=moved), tmpl, s, device="cpu")
    assert np.abs(used.points - without.points).max() > 0.1          # as ordinary key points they pull the fit
