import json

import numpy as np
import pytest
from pxr import Usd, UsdGeom

import warpface
from warpface.settings import InsertionSettings, TrackSettings
from warpface.usd import check_file, read_tracked
from warpface.usd.validate import usd_validation_errors


@pytest.fixture(scope="module")
def tracked(small_capture, tmp_path_factory):
    path, _ = small_capture
    cap = warpface.read_capture(path)
    res = warpface.track(cap, TrackSettings(device="cpu", insertion=InsertionSettings(iterations=1, candidates=500)))
    out = str(tmp_path_factory.mktemp("out") / "tracked.usdc")
    warpface.write_tracked(out, res, cap)
    return out, res, cap


def test_output_contract(tracked):
    out, res, cap = tracked
    st = Usd.Stage.Open(out)
    assert st.GetDefaultPrim().GetPath() == "/Tracked"
    assert UsdGeom.GetStageMetersPerUnit(st) == pytest.approx(cap.meters_per_unit)
    assert st.GetStartTimeCode() == cap.times[0] and st.GetEndTimeCode() == cap.times[-1]
    assert st.GetTimeCodesPerSecond() == cap.time_codes_per_second
    face = UsdGeom.Points(st.GetPrimAtPath("/Tracked/face"))
    times = face.GetPointsAttr().GetTimeSamples()
    assert times == list(cap.times)
    assert face.GetExtentAttr().GetTimeSamples() == times
    n = len(cap.scans[cap.reference])
    for t in times:
        assert len(face.GetPointsAttr().Get(t)) == n
    err = UsdGeom.PrimvarsAPI(face).GetPrimvar("trackingError")
    assert err.GetInterpolation() == "vertex" and len(err.Get(times[1])) == n
    col = face.GetDisplayColorPrimvar()
    assert col.GetInterpolation() == "vertex" and len(col.Get(times[1])) == n
    kp = st.GetPrimAtPath("/Tracked/keypoints")
    origin = list(kp.GetAttribute("warpface:origin").Get())
    assert set(origin) <= {"landmark", "added"} and "added" in origin
    assert len(UsdGeom.Points(kp).GetIdsAttr().Get()) == len(origin)
    cld = st.GetRootLayer().customLayerData["warpface"]
    assert all(isinstance(v, str) for v in cld.values())
    table = json.loads(cld["iterations"])
    assert table[0]["iteration"] == 0 and {"mean_mm", "rmse_mm", "keypoints", "seconds"} <= set(table[0])
    json.loads(cld["parameters"])


def test_usd_validation_and_check_are_clean(tracked):
    out, _, _ = tracked
    assert usd_validation_errors(Usd.Stage.Open(out)) == []
    assert check_file(out) == []


def test_reference_frame_is_the_reference_scan(tracked):
    out, res, cap = tracked
    assert np.allclose(res.points[cap.reference], cap.scans[cap.reference], atol=1e-4)


def test_read_tracked_round_trip(tracked):
    out, res, _ = tracked
    d = read_tracked(out)
    assert np.allclose(d.points, res.points)
    assert list(d.keypoints.origin) == list(res.keypoints.origin)
    assert np.array_equal(d.keypoints.ids, res.keypoints.ids)
    assert np.allclose(d.keypoints.confidence, res.keypoints.confidence)
    assert [r.mean_mm for r in d.iterations] == [r.mean_mm for r in res.iterations]
    assert d.reference == 0 and d.topology is None


def test_mesh_output_keeps_static_topology_and_normals(tmp_path, sample):
    path = str(tmp_path / "mesh.usdc")
    sample.write_capture(path, sample.build_capture(points=2000, frames=3), mesh=True)
    cap = warpface.read_capture(path)
    res = warpface.track(cap, TrackSettings(device="cpu", insertion=InsertionSettings(iterations=0)))
    out = str(tmp_path / "tracked.usda")
    warpface.write_tracked(out, res, cap)
    assert open(out).read(8) == "#usda 1."
    st = Usd.Stage.Open(out)
    m = UsdGeom.Mesh(st.GetPrimAtPath("/Tracked/face"))
    assert m.GetSubdivisionSchemeAttr().Get() == "none"
    assert m.GetFaceVertexIndicesAttr().GetNumTimeSamples() == 0
    assert len(m.GetNormalsAttr().GetTimeSamples()) == 3
    nrm = np.asarray(m.GetNormalsAttr().Get(1))
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-4)
    assert check_file(out) == []


def test_check_reports_broken_files(tmp_path, tracked):
    out, _, _ = tracked
    bad = str(tmp_path / "broken.usda")
    st = Usd.Stage.Open(out)
    st.Export(bad)
    st = Usd.Stage.Open(bad)
    UsdGeom.Points(st.GetPrimAtPath("/Tracked/face")).GetExtentAttr().Clear()
    st.GetRootLayer().Save()
    problems = check_file(bad)
    assert any("extent" in p for p in problems)


@pytest.mark.parametrize("layout", ["single", "per-frame-prims", "clips"])
def test_layouts_round_trip_clean(tmp_path, sample, layout):
    path = str(tmp_path / "mesh.usdc")
    sample.write_capture(path, sample.build_capture(points=1500, frames=4), mesh=True)
    cap = warpface.read_capture(path)
    res = warpface.track(cap, TrackSettings(device="cpu", insertion=InsertionSettings(iterations=0)))
    out = str(tmp_path / f"tracked-{layout}.usdc")
    warpface.write_tracked(out, res, cap, warpface.OutputSettings(layout=layout))
    st = Usd.Stage.Open(out)
    assert usd_validation_errors(st) == []
    assert check_file(out) == []
    if layout == "per-frame-prims":
        kids = st.GetPrimAtPath("/Tracked/frames").GetChildren()
        assert len(kids) == 4
        for ti, k in enumerate(kids):
            im = UsdGeom.Imageable(k)
            assert im.ComputeVisibility(cap.times[ti]) == "inherited"
            assert im.ComputeVisibility(cap.times[(ti + 1) % 4]) == "invisible"
            assert np.allclose(np.asarray(UsdGeom.Mesh(k).GetPointsAttr().Get()), res.points[ti], atol=1e-5)
    else:
        face = UsdGeom.Mesh(st.GetPrimAtPath("/Tracked/face"))
        for ti, t in enumerate(cap.times):
            assert np.allclose(np.asarray(face.GetPointsAttr().Get(t)), res.points[ti], atol=1e-5)
            assert face.GetExtentAttr().Get(t) is not None
        if layout == "clips":
            import os
            clip_dir = out[:-5] + "_clips"
            assert sorted(os.listdir(clip_dir)) == [f"frame_{i:04d}.usdc" for i in range(4)]
            clip = Usd.Stage.Open(os.path.join(clip_dir, "frame_0002.usdc"))
            assert clip.GetStartTimeCode() == clip.GetEndTimeCode() == cap.times[2]


def test_head_motion_round_trips(tracked):
    out, res, _ = tracked
    d = read_tracked(out)
    assert d.head is not None
    R, t = d.head.rotation, d.head.translation
    assert np.allclose(R, res.head.rotation, atol=1e-6) and np.allclose(t, res.head.translation, atol=1e-5)
    x = np.array([1.0, 2.0, 3.0])
    st = Usd.Stage.Open(out)
    m = UsdGeom.Xformable(st.GetPrimAtPath("/Tracked/head")).GetLocalTransformation(res.times[2])
    got = np.array(m.Transform(tuple(x)))
    assert np.allclose(got, res.head.rotation[2] @ x + res.head.translation[2], atol=1e-5)


@pytest.mark.parametrize("cores", [1, 16])
def test_display_colours_are_the_error_heat_map_at_every_sample(tracked, tmp_path, monkeypatch, cores):
    # a host of many cores makes the colours on threads before authoring; one core makes each frame's as it goes
    from warpface.heatmap import heat_colors
    from warpface.usd import tracked as writer
    _, res, cap = tracked
    monkeypatch.setattr(writer.os, "cpu_count", lambda: cores)
    out = str(tmp_path / "colours.usdc")
    warpface.write_tracked(out, res, cap)
    st = Usd.Stage.Open(out)
    face = UsdGeom.Points(st.GetPrimAtPath("/Tracked/face"))
    vmax = warpface.OutputSettings().heatmap_max_mm / cap.mm_per_unit
    for ti, t in enumerate(res.times):
        got = np.asarray(face.GetDisplayColorPrimvar().Get(t))
        assert np.array_equal(got, heat_colors(res.error[ti], vmax)), ti


@pytest.mark.parametrize("cores", [1, 4, 16])
def test_heat_colours_come_in_frame_order_in_blocks(monkeypatch, cores):
    # a long take's colours are made a block of frames at a time (8 frames a block with 4 cores), in frame order
    from warpface.heatmap import heat_colors
    from warpface.usd import tracked as writer
    monkeypatch.setattr(writer.os, "cpu_count", lambda: cores)
    err = np.random.default_rng(3).random((21, 500)).astype(np.float32) * 0.3
    got = list(writer._heat_colours(err, 0.2))
    assert len(got) == 21
    for ti in range(21):
        assert np.array_equal(got[ti], heat_colors(err[ti], 0.2)), ti
