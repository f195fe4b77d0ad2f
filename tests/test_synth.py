"""The virtual scanner: visible-surface points with their truth, images, cameras, and the `synth` command."""
import os
import subprocess
import sys

import numpy as np
import trimesh
from pxr import Usd, UsdGeom, Vt
from support import usd_validation_errors

from warpface.cameras import camera_rig
from warpface.render import MeshCaster, shade, splat
from warpface.settings import ScannerSettings
from warpface.synth import barycentric_points, synthesize


def _ball(frames=3):
    m = trimesh.creation.icosphere(subdivisions=4, radius=5.0)
    V = np.stack([m.vertices * (1.0 + 0.05 * t) for t in range(frames)]).astype(np.float32)
    return V, np.asarray(m.faces)


def test_scan_is_the_visible_surface_with_truth(device):
    V, F = _ball()
    st = ScannerSettings(cameras=2, points=20000, noise_mm=0.0, outliers=0.01, image_size=(128, 128), seed=1)
    syn = synthesize(V, F, settings=st, mm_per_unit=10.0, device=device)
    assert len(syn.scans) == 3 and len(syn.cameras) == 2 and len(syn.images[0]) == 3
    for t, (P, f, b) in enumerate(zip(syn.scans, syn.truth_face, syn.truth_bary)):
        inl = f >= 0
        assert abs((~inl).mean() - 0.01) < 0.005
        # without noise every inlier is on the mesh (a 5 cm sphere, scaled per frame)...
        truth = barycentric_points(V[t], F, f, b)
        assert np.abs(truth[inl] - P[inl]).max() < 1e-3
        r = np.linalg.norm(P[inl], axis=1)
        assert np.abs(r - 5.0 * (1 + 0.05 * t)).max() < 0.05
        # ...and only where some camera sees the ball: facing at least one camera centre
        dirs = np.stack([c[t].centre / np.linalg.norm(c[t].centre) for c in syn.cameras])
        facing = (P[inl] / np.linalg.norm(P[inl], axis=1, keepdims=True)) @ dirs.T
        assert facing.max(1).min() > -0.05
    img = syn.images[1][0]
    assert img.shape == (128, 128) and img.dtype == np.uint8
    assert img[64, 64] > 100 and img[2, 2] == 0                  # the ball in the middle, background black


def test_noise_and_seed(device):
    V, F = _ball(2)
    st = ScannerSettings(cameras=1, points=5000, noise_mm=0.5, outliers=0.0, image_size=(96, 96), seed=3)
    a = synthesize(V, F, settings=st, mm_per_unit=10.0, device=device)
    b = synthesize(V, F, settings=st, mm_per_unit=10.0, device=device)
    np.testing.assert_array_equal(a.scans[1], b.scans[1])
    r = np.linalg.norm(a.scans[0], axis=1) - 5.0
    assert 0.03 < r.std() < 0.07                                 # 0.5 mm = 0.05 cm along the rays


def test_splat_matches_ray_cast_depth(device):
    V, F = _ball(1)
    cam = camera_rig((0, 0, 0), 5.0, 40.0, yaws_deg=(0,), image_size=(96, 96))[0]
    h = MeshCaster(V[0], F, device=device).cast(cam)
    pts = trimesh.Trimesh(V[0], F).sample(40000, seed=0) if "seed" in trimesh.Trimesh.sample.__code__.co_varnames \
        else trimesh.sample.sample_surface(trimesh.Trimesh(V[0], F), 40000)[0]
    val, zbuf = splat(np.asarray(pts), np.ones(len(pts)), cam, device=device, radius=0)
    both = h.hit & np.isfinite(zbuf)
    assert both.sum() > 0.7 * h.hit.sum()
    assert np.median(np.abs(zbuf[both] - h.depth[both])) < 0.05
    assert np.nanmax(np.abs(val - 1.0)) < 1e-5
    assert shade(h)[48, 48] > shade(h)[48, 10]                   # lit from the camera: brighter facing it


def _animated_mesh_file(path, frames=3, landmark_vertices=None):
    V, F = _ball(frames)
    st = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageMetersPerUnit(st, 0.01)
    st.SetStartTimeCode(0)
    st.SetEndTimeCode(frames - 1)
    m = UsdGeom.Mesh.Define(st, "/Perf/head")
    st.SetDefaultPrim(st.GetPrimAtPath("/Perf"))
    m.GetFaceVertexCountsAttr().Set(Vt.IntArray([3] * len(F)))
    m.GetFaceVertexIndicesAttr().Set(Vt.IntArray(F.ravel().tolist()))
    for t in range(frames):
        m.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(V[t])), t)
    if landmark_vertices is not None:
        m.GetPrim().CreateAttribute("warpface:landmarkVertices", __import__("pxr").Sdf.ValueTypeNames.IntArray).Set(
            Vt.IntArray(list(landmark_vertices)))
    st.GetRootLayer().Save()
    return V, F


def _cli(*args):
    p = subprocess.run([sys.executable, "-m", "warpface", *args], capture_output=True, text=True)
    return p.returncode, p.stderr


def test_synth_command_writes_capture_images_and_truth(tmp_path):
    src = str(tmp_path / "perf.usda")
    V, F = _animated_mesh_file(src, landmark_vertices=[0, 5, 9])
    out = str(tmp_path / "cap.usdc")
    rc, err = _cli("synth", src, out, "--cameras", "2", "--points", "3000", "--image-size", "64x48",
                   "--write-landmarks", "--device", "cpu", "--quiet")
    assert rc == 0, err
    assert usd_validation_errors(out) == []
    st = Usd.Stage.Open(out)
    assert UsdGeom.Points(st.GetPrimAtPath("/Capture/scan")).GetPointsAttr().GetNumTimeSamples() == 3
    cams = [p for p in st.Traverse() if p.IsA(UsdGeom.Camera)]
    assert len(cams) == 2
    img = cams[0].GetAttribute("warpface:image").Get(2)
    assert not os.path.isabs(img) and os.path.isfile(os.path.join(str(tmp_path), img))
    lm = np.asarray(UsdGeom.Points(st.GetPrimAtPath("/Capture/landmarks")).GetPointsAttr().Get(1))
    np.testing.assert_allclose(lm, V[1][[0, 5, 9]], atol=1e-5)
    truth = np.load(str(tmp_path / "cap.truth.npz"))
    assert truth["offsets"][-1] == len(truth["face"]) and truth["vertices"].shape == V.shape
    # the capture reads back, with views to detect key points in
    from warpface.usd import read_capture
    cap = read_capture(out, detect=True)
    assert cap.keypoints is None and len(cap.views) == 2 and cap.views[0].image(0).shape == (48, 64)


def test_synth_bad_input(tmp_path):
    src = str(tmp_path / "perf.usda")
    _animated_mesh_file(src)
    rc, err = _cli("synth", src, src, "--quiet")
    assert rc == 1 and "refusing to overwrite" in err and "Traceback" not in err
    rc, err = _cli("synth", src, str(tmp_path / "o.usdc"), "--write-landmarks", "--quiet")
    assert rc == 1 and "landmarkVertices" in err and len(err.strip().splitlines()) == 1
    rc, err = _cli("synth", src, str(tmp_path / "o.usdc"), "--image-size", "big")
    assert rc == 2
    st = Usd.Stage.CreateNew(str(tmp_path / "static.usda"))
    UsdGeom.Mesh.Define(st, "/m").GetPointsAttr().Set(Vt.Vec3fArray([(0, 0, 0)]))
    st.GetRootLayer().Save()
    rc, err = _cli("synth", str(tmp_path / "static.usda"), str(tmp_path / "o.usdc"))
    assert rc == 1 and "time-sampled points" in err
    assert not os.path.exists(str(tmp_path / "o.usdc"))


def test_synth_reads_blend_shape_weights(tmp_path):
    """A mesh plus blend-shape weights (UsdSkel) is an animated mesh too."""
    from pxr import UsdSkel

    from warpface.usd.synthetic import read_animated_mesh
    V, F = _ball(1)
    path = str(tmp_path / "bs.usda")
    st = Usd.Stage.CreateNew(path)
    root = UsdSkel.Root.Define(st, "/Rig")
    st.SetDefaultPrim(root.GetPrim())
    skel = UsdSkel.Skeleton.Define(st, "/Rig/skel")
    anim = UsdSkel.Animation.Define(st, "/Rig/skel/anim")
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    m = UsdGeom.Mesh.Define(st, "/Rig/head")
    m.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(V[0])))
    m.GetFaceVertexCountsAttr().Set(Vt.IntArray([3] * len(F)))
    m.GetFaceVertexIndicesAttr().Set(Vt.IntArray(F.ravel().tolist()))
    b = UsdSkel.BindingAPI.Apply(m.GetPrim())
    b.CreateSkeletonRel().SetTargets([skel.GetPath()])
    b.CreateBlendShapesAttr().Set(["puff", "lift"])
    shapes = []
    for name, off, idx in (("puff", 0.1 * V[0], None), ("lift", np.tile([0, 1.0, 0], (3, 1)), [0, 1, 2])):
        bs = UsdSkel.BlendShape.Define(st, f"/Rig/head/{name}")
        bs.CreateOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(off, np.float32)))
        if idx is not None:
            bs.CreatePointIndicesAttr().Set(Vt.IntArray(idx))
        shapes.append(bs.GetPath())
    b.CreateBlendShapeTargetsRel().SetTargets(shapes)
    anim.CreateBlendShapesAttr().Set(["lift", "puff"])
    for t, (wl, wp_) in enumerate([(0.0, 0.0), (1.0, 0.5), (0.5, 1.0)]):
        anim.CreateBlendShapeWeightsAttr().Set(Vt.FloatArray([wl, wp_]), t)
    st.GetRootLayer().Save()
    m = read_animated_mesh(path)
    assert m["vertices"].shape == (3, len(V[0]), 3) and list(m["times"]) == [0.0, 1.0, 2.0]
    want = V[0] * 1.05
    want[:3] += [0, 1.0, 0]
    np.testing.assert_allclose(m["vertices"][1], want, atol=1e-5)
    np.testing.assert_allclose(m["vertices"][0], V[0], atol=1e-6)


def test_sample_performance_scans_into_a_capture_with_images(sample, tmp_path):
    perf = str(tmp_path / "perf.usdc")
    sample.write_performance(perf, frames=3, n=30)
    out = str(tmp_path / "scanned.usdc")
    rc, err = _cli("synth", perf, out, "--points", "4000", "--image-size", "96x96", "--write-landmarks", "--quiet",
                   "--device", "cpu")
    assert rc == 0, err
    from warpface.usd import read_capture
    cap = read_capture(out)
    assert cap.keypoints.shape == (3, len(sample.KEYPOINT_UV), 3) and np.isfinite(cap.keypoints).all()
    assert cap.frames == 3 and len(cap.scans[0]) > 3000
