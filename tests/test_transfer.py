import numpy as np
import pytest
from pxr import Usd, UsdGeom
from support import run_cli, tracked_scene, write_face

import warpface
from warpface.geometry import Topology
from warpface.settings import TransferSettings
from warpface.transfer import transfer_motion
from warpface.usd.validate import usd_validation_errors


def _pair(sample, frames=4):
    """Source: the procedural face with its expression; target: a wider, longer face; truth: the target with the
    same expression displacements.
    """
    uv, counts, idx = sample.grid_mesh(30)
    w = np.stack([np.linspace(0, 1, frames), np.linspace(0, 0.6, frames), np.zeros(frames)], 1)
    S = np.stack([sample.surface(uv[:, 0], uv[:, 1], *w[f]) for f in range(frames)]).astype(np.float32)
    lm_uv = sample.KEYPOINT_UV
    K = np.stack([sample.surface(lm_uv[:, 0], lm_uv[:, 1], *w[f]) for f in range(frames)]).astype(np.float32)
    scale = np.array([1.15, 1.05, 1.0])
    T0 = (S[0] * scale).astype(np.float32)
    truth = T0[None] + (S - S[0][None])
    src = tracked_scene(S, K)
    return src, T0, (K[0] * scale).astype(np.float32), truth, (counts, idx)


@pytest.mark.parametrize("method", ["displacement", "paper"])
def test_each_method_moves_the_target_like_the_source(device, sample, method):
    src, T0, lm, truth, _ = _pair(sample)
    pred = transfer_motion(src, T0, lm, np.arange(len(lm)), TransferSettings(method=method, device=device))
    assert pred.shape == truth.shape
    rel = np.linalg.norm(pred - truth, axis=2).sum() / np.linalg.norm(truth - T0[None], axis=2).sum()
    assert rel < (0.2 if method == "displacement" else 1.5), rel
    assert np.linalg.norm(pred[0] - T0, axis=1).max() < 0.05     # frame 0 is the rest pose


def _write_target(path, T0, lm, ids, topo):
    write_face(path, T0, topo[0], topo[1], lm, ids, root="/Double")


def test_cli_transfer_end_to_end_and_bad_inputs(sample, small_capture, tmp_path):
    tracked = str(tmp_path / "tracked.usdc")
    rc, _, err = run_cli("usd", small_capture[0], tracked, "--iterations", "0", "--quiet", "--device", "cpu")
    assert rc == 0, err
    src = warpface.usd.read_tracked(tracked)
    cap = warpface.read_capture(small_capture[0])
    _, T0, _, _, topo = _pair(sample)
    lm = cap.keypoints[0] * np.float32(1.1)
    target = str(tmp_path / "double.usda")
    _write_target(target, T0, lm, np.arange(30), topo)
    out = str(tmp_path / "out.usdc")
    rc, _, err = run_cli("transfer", tracked, target, out, "--device", "cpu", "--quiet")
    assert rc == 0, err
    st = Usd.Stage.Open(out)
    face = UsdGeom.Mesh(st.GetPrimAtPath("/Transferred/face"))
    assert face.GetPointsAttr().GetTimeSamples() == list(src.times)
    assert face.GetExtentAttr().GetTimeSamples() == list(src.times)
    assert face.GetSubdivisionSchemeAttr().Get() == "none"
    assert usd_validation_errors(st) == []
    # a raw capture is not a tracked result
    rc, _, err = run_cli("transfer", small_capture[0], target, str(tmp_path / "x.usdc"), "--quiet")
    assert rc == 1 and "warpface usd" in err and "Traceback" not in err
    # landmark ids that do not match
    bad = str(tmp_path / "badids.usda")
    _write_target(bad, T0, lm, np.arange(1000, 1030), topo)
    rc, _, err = run_cli("transfer", tracked, bad, str(tmp_path / "y.usdc"), "--quiet")
    assert rc == 1 and "ids" in err
    # no landmarks at all
    nolm = str(tmp_path / "nolm.usda")
    _write_target(nolm, T0, None, None, topo)
    rc, _, err = run_cli("transfer", tracked, nolm, str(tmp_path / "z.usdc"), "--quiet")
    assert rc == 1 and "landmarks" in err


def _ict_pair(shared_dir):
    """ICT identities A (source, smiling and opening the jaw over 3 frames) and B (target), from the shared face
    model: A's face (3, V, 3), B's (V, 3), the truth (B with the same expression, (3, V, 3)), their 68 landmarks
    ((3, 68, 3) and (68, 3)) and the face's triangles (F, 3).
    """
    import os

    from warpface.geometry import Topology
    d = np.load(os.path.join(shared_dir, "data", "ict-face", "ict_face_light.npz"))
    names = [str(s) for s in d["expression_names"]]
    fe, lm = int(d["face_vertex_end"]), d["landmarks68"]
    tris = Topology(d["face_vertex_counts"], d["face_vertex_indices"]).triangles()
    tris = tris[(tris < fe).all(1)]
    rng = np.random.default_rng(101)
    A = d["neutral"] + np.tensordot(rng.normal(size=100), d["identity_deltas"], axes=1)
    B = d["neutral"] + np.tensordot(rng.normal(size=100), d["identity_deltas"], axes=1)
    E = [w * (0.7 * d["expression_deltas"][names.index("jawOpen")] + d["expression_deltas"][names.index("mouthSmile_L")])
         for w in (0.0, 0.5, 1.0)]
    S = np.stack([A + e for e in E])[:, :fe].astype(np.float32)
    truth = np.stack([B + e for e in E])[:, :fe]
    return S, B[:fe], truth, np.stack([A[lm] + e[lm] for e in E]).astype(np.float32), B[lm], tris


def _relative_error(src, T0, lm, truth, tris, settings):
    pred = transfer_motion(src, T0, lm, np.arange(len(lm)), settings, target_triangles=tris)
    return np.linalg.norm(pred - truth, axis=2).sum() / np.linalg.norm(truth - T0[None], axis=2).sum()


def test_surface_correspondence_on_ict_beats_the_landmark_reference(shared_dir):
    # the landmark-map nearest copy crosses the lips and goes wrong where the jaw opens
    S, T0, truth, K, lm, tris = _ict_pair(shared_dir)
    src = tracked_scene(S, K, triangles=tris)
    surface = _relative_error(src, T0, lm, truth, tris, TransferSettings(device="cpu", refine=2))
    landmarks = _relative_error(src, T0, lm, truth, tris, TransferSettings(device="cpu", correspondence="landmarks"))
    assert surface < 0.05 and surface < 0.6 * landmarks, (surface, landmarks)


def test_point_cloud_source_on_ict_beats_the_landmark_reference(shared_dir):
    """A tracked point cloud (no topology): 30k points on A's face followed through the frames. Its normals come
    from the points alone, oriented over the surface and kept apart at the lips by their motion.
    """
    S, T0, truth, K, lm, tris = _ict_pair(shared_dir)
    rng = np.random.default_rng(5)
    v = S[0].astype(np.float64)
    area = np.linalg.norm(np.cross(v[tris[:, 1]] - v[tris[:, 0]], v[tris[:, 2]] - v[tris[:, 0]]), axis=1)
    tri = rng.choice(len(tris), size=30_000, p=area / area.sum())
    a, b = np.sqrt(rng.random(len(tri))), rng.random(len(tri))
    bary = np.stack([1 - a, a * (1 - b), a * b], 1)
    points = np.einsum("nk,tnkd->tnd", bary, S[:, tris[tri]]).astype(np.float32)
    src = tracked_scene(points, K)
    surface = _relative_error(src, T0, lm, truth, tris, TransferSettings(device="cpu", refine=2))
    landmarks = _relative_error(src, T0, lm, truth, tris, TransferSettings(device="cpu", correspondence="landmarks"))
    assert surface < 0.6 * landmarks, (surface, landmarks)


def test_displacement_smoothing_denoises_a_point_cloud_source_and_leaves_a_mesh_source_alone(device, sample):
    """A point-cloud source's copied displacements carry its sampling; the umbrella passes on the target mesh
    lower that noise (here: 0.02 per point on the source's motion) and leave a constant part of the field as it is.
    A mesh source is copied vertex for vertex: the setting does not touch it.
    """
    src, T0, lm, truth, (counts, idx) = _pair(sample)
    tris = Topology(np.asarray(counts), np.asarray(idx)).triangles()
    rng = np.random.default_rng(3)
    noisy = src.points + np.concatenate([np.zeros((1,) + src.points.shape[1:]),
                                         rng.normal(scale=0.02, size=(len(src.points) - 1,) + src.points.shape[1:])]
                                        ).astype(np.float32)
    pts = tracked_scene(noisy, src.keypoints.positions)

    def err(scene, n):
        pred = transfer_motion(scene, T0, lm, np.arange(len(lm)), TransferSettings(device=device,
                               displacement_smoothing=n), target_triangles=tris)
        return pred, float(np.linalg.norm(pred - truth, axis=2).mean())

    (_, e0), (p2, e2) = err(pts, 0), err(pts, 2)
    assert e2 < 0.8 * e0, (e0, e2)
    # a uniform shift of every source point in every frame after the first reaches the target unchanged
    shift = np.array([0.3, -0.2, 0.1], np.float32)
    later = (np.arange(len(noisy)) > 0).astype(np.float32)[:, None, None] * shift
    moved = tracked_scene(noisy + later, src.keypoints.positions + later)
    p2s, _ = err(moved, 2)
    np.testing.assert_allclose(p2s[1:] - p2[1:], np.broadcast_to(shift, p2[1:].shape), atol=2e-4)
    meshed = tracked_scene(src.points, src.keypoints.positions, triangles=tris)
    assert np.array_equal(err(meshed, 0)[0], err(meshed, 3)[0])


def test_a_point_cloud_source_is_matched_with_its_own_facing_threshold(device, sample):
    """Each source reads its own facing threshold: a mesh ``facing_cos``, a point cloud ``facing_cos_points``.

    Neither reads the other's, and a point cloud's matches move with its own. (A mesh source that shares the
    target's vertices matches each vertex to itself whatever the threshold.)
    """
    src, T0, lm, _, (counts, idx) = _pair(sample)
    tris = Topology(np.asarray(counts), np.asarray(idx)).triangles()
    pts = tracked_scene(src.points, src.keypoints.positions)
    meshed = tracked_scene(src.points, src.keypoints.positions, triangles=tris)

    def run(scene, **kw):
        st = TransferSettings(device=device, refine=2, displacement_smoothing=0, **kw)
        return transfer_motion(scene, T0, lm, np.arange(len(lm)), st, target_triangles=tris)

    for scene, other in ((pts, "facing_cos"), (meshed, "facing_cos_points")):
        base = run(scene)
        assert np.array_equal(base, run(scene, **{other: 0.99})), other
    assert not np.array_equal(run(pts), run(pts, facing_cos_points=0.99))
