import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, Vt

from warpface.errors import WarpfaceError
from warpface.settings import CaptureSettings
from warpface.usd import read_capture


def test_reads_points_capture(small_capture):
    path, cap = small_capture
    c = read_capture(path)
    assert c.frames == 6 and c.scan_prim == "/Capture/scan"
    assert c.keypoints.shape == (6, 30, 3) and c.keypoints.dtype == np.float32
    assert [len(s) for s in c.scans] == [len(s) for s in cap["scans"]]
    assert c.meters_per_unit == pytest.approx(0.01) and c.topology is None
    assert np.allclose(c.scans[2], cap["scans"][2])


def test_frames_and_reference_selection(small_capture):
    path, _ = small_capture
    c = read_capture(path, CaptureSettings(frames="0:4x2", reference_frame=3))
    assert list(c.times) == [0, 2, 3, 4]
    assert c.times[c.reference] == 3


def test_missing_keypoints_nan_and_confidence(tmp_path, sample):
    path = str(tmp_path / "c.usda")
    cap = sample.build_capture(points=2000, frames=4, seed=1)
    cap["keypoints"][2, 5] = np.nan
    sample.write_capture(path, cap)
    st = Usd.Stage.Open(path)
    conf = UsdGeom.PrimvarsAPI(st.GetPrimAtPath("/Capture/landmarks")).CreatePrimvar(
        "confidence", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
    for t in range(4):
        c = np.ones(30, np.float32)
        if t == 1:
            c[7] = 0
        conf.Set(Vt.FloatArray.FromNumpy(c), t)
    st.GetRootLayer().Save()
    c = read_capture(path)
    assert np.isnan(c.keypoints[2, 5]).all() and np.isnan(c.keypoints[1, 7]).all()
    assert np.isfinite(c.keypoints[0]).all()
    # one line says what is hidden, where first, and that nothing else is lost
    hidden = [w for w in c.warnings if "hidden" in w]
    assert len(hidden) == 1 and "2 key point(s)" in hidden[0] and "2 frame(s)" in hidden[0]
    assert f"id {c.keypoint_ids[7]} at time 1" in hidden[0]


def test_mesh_with_time_sampled_topology_and_value_clips(tmp_path, sample):
    # a mesh scan whose frames live in clip layers, composed through Usd.Stage
    cap = sample.build_capture(points=2000, frames=3, seed=2)
    uv, counts, idx = sample.grid_mesh(20)
    clips = []
    for t in range(3):
        p = str(tmp_path / f"clip{t}.usdc")
        st = Usd.Stage.CreateNew(p)
        m = UsdGeom.Mesh.Define(st, "/Capture/scan")
        pts = sample.surface(uv[:, 0], uv[:, 1], *cap["weights"][t]).astype(np.float32)
        m.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(pts), t)
        m.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(counts), t)
        m.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(idx.astype(np.int32)), t)
        st.SetStartTimeCode(t)
        st.SetEndTimeCode(t)
        st.GetRootLayer().Save()
        clips.append(p)
    main = str(tmp_path / "main.usda")
    st = Usd.Stage.CreateNew(main)
    UsdGeom.SetStageMetersPerUnit(st, 0.01)
    m = UsdGeom.Mesh.Define(st, "/Capture/scan")
    clip = Usd.ClipsAPI(m.GetPrim())
    clip.SetClipAssetPaths(Sdf.AssetPathArray([f"./clip{t}.usdc" for t in range(3)]))
    clip.SetClipPrimPath("/Capture/scan")
    clip.SetClipActive(Vt.Vec2dArray([(t, t) for t in range(3)]))
    clip.SetClipTimes(Vt.Vec2dArray([(t, t) for t in range(3)]))
    lm = UsdGeom.Points.Define(st, "/Capture/landmarks")
    for t in range(3):
        lm.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(cap["keypoints"][t]), t)
    st.GetRootLayer().Save()
    c = read_capture(main)
    assert c.frames == 3 and c.topology is not None
    assert len(c.topology.counts) == len(counts)
    assert c.scans[1].shape == (len(uv), 3)


def test_missing_meters_per_unit_warns(tmp_path, sample):
    path = str(tmp_path / "nounits.usda")
    sample.write_capture(path, sample.build_capture(points=1500, frames=3), meters_per_unit=None)
    c = read_capture(path)
    assert c.meters_per_unit == 0.01
    assert any("metersPerUnit" in w for w in c.warnings)


@pytest.mark.parametrize("case", ["no_file", "not_usd", "truncated", "no_pointbased", "one_frame", "no_keypoints",
                                  "count_changes"])
def test_bad_input_gives_one_line_error(tmp_path, sample, small_capture, case):
    p = str(tmp_path / "bad.usda")
    if case == "no_file":
        p = str(tmp_path / "missing.usdc")
    elif case == "not_usd":
        open(p, "w").write("hello, I am not USD\n")
    elif case == "truncated":
        p = str(tmp_path / "trunc.usdc")
        data = open(small_capture[0], "rb").read()
        open(p, "wb").write(data[: len(data) // 3])
    elif case == "no_pointbased":
        st = Usd.Stage.CreateNew(p)
        UsdGeom.Xform.Define(st, "/Capture")
        st.GetRootLayer().Save()
    elif case == "one_frame":
        sample.write_capture(p, sample.build_capture(points=1000, frames=1))
    elif case == "no_keypoints":
        sample.write_capture(p, sample.build_capture(points=1000, frames=3))
        st = Usd.Stage.Open(p)
        st.RemovePrim("/Capture/landmarks")
        st.GetRootLayer().Save()
    elif case == "count_changes":
        sample.write_capture(p, sample.build_capture(points=1000, frames=3))
        st = Usd.Stage.Open(p)
        a = UsdGeom.Points(st.GetPrimAtPath("/Capture/landmarks")).GetPointsAttr()
        a.Set(Vt.Vec3fArray.FromNumpy(np.zeros((12, 3), np.float32)), 2)
        st.GetRootLayer().Save()
    with pytest.raises(WarpfaceError) as e:
        read_capture(p)
    msg = str(e.value)
    assert "\n" not in msg and (p in msg or "/Capture" in msg)
    assert "pxrInternal" not in msg and ".cpp" not in msg       # OpenUSD's message, not its C++ location
    if case == "truncated":
        assert "truncated" in msg


def test_nan_points_and_empty_frames_are_skipped_with_warnings(tmp_path, sample):
    cap = sample.build_capture(points=1500, frames=4)
    cap["scans"][1][:10] = np.nan
    cap["scans"][2] = np.zeros((0, 3), np.float32)
    p = str(tmp_path / "holes.usdc")
    sample.write_capture(p, cap)
    c = read_capture(p)
    assert c.frames == 3 and list(c.times) == [0, 1, 3] and list(c.skipped_times) == [2]
    assert c.skipped_keypoints.shape == (1, c.keypoints.shape[1], 3)
    assert np.isfinite(c.scans[1]).all()
    assert any("NaN" in w for w in c.warnings) and any("empty" in w for w in c.warnings)
    cap["scans"][0][0] = np.nan
    sample.write_capture(str(tmp_path / "refnan.usdc"), cap)
    with pytest.raises(WarpfaceError, match="reference frame"):
        read_capture(str(tmp_path / "refnan.usdc"))


def _author_colours(path, colours, interpolation=UsdGeom.Tokens.vertex):
    """Author primvars:displayColor (per frame, (n_t, 3) each) on a written capture's scan."""
    st = Usd.Stage.Open(path)
    pv = UsdGeom.PrimvarsAPI(st.GetPrimAtPath("/Capture/scan")).CreatePrimvar(
        "displayColor", Sdf.ValueTypeNames.Color3fArray, interpolation)
    for t, c in enumerate(colours):
        pv.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(c, np.float32)), t)
    st.GetRootLayer().Save()


def test_scan_colours_are_read_as_luminance_and_follow_the_dropped_points(tmp_path, sample):
    cap = sample.build_capture(points=1500, frames=4, seed=3)
    rng = np.random.default_rng(0)
    rgb = [rng.random((len(s), 3)).astype(np.float32) for s in cap["scans"]]
    cap["scans"][1][:10] = np.nan                  # these points' colours go with them
    cap["scans"][2] = np.zeros((0, 3), np.float32)
    rgb[2] = np.zeros((0, 3), np.float32)
    p = str(tmp_path / "colour.usdc")
    sample.write_capture(p, cap)
    _author_colours(p, rgb)
    c = read_capture(p)
    luma = [x @ np.array([0.2126, 0.7152, 0.0722], np.float32) for x in rgb]
    assert len(c.colours) == c.frames == 3
    np.testing.assert_allclose(c.colours[0], luma[0], rtol=1e-6)
    np.testing.assert_allclose(c.colours[1], luma[1][10:], rtol=1e-6)
    np.testing.assert_allclose(c.colours[2], luma[3], rtol=1e-6)
    assert all(len(x) == len(s) and x.dtype == np.float32 for x, s in zip(c.colours, c.scans))


def test_scan_colours_that_do_not_match_the_points_are_left_out_with_a_warning(tmp_path, sample):
    cap = sample.build_capture(points=1200, frames=3, seed=4)
    p = str(tmp_path / "short.usdc")
    sample.write_capture(p, cap)
    _author_colours(p, [np.full((len(s) - (t == 1), 3), 0.5, np.float32) for t, s in enumerate(cap["scans"])])
    c = read_capture(p)
    assert c.colours is None
    assert any("displayColor" in w and "expected" in w for w in c.warnings)
    q = str(tmp_path / "constant.usdc")
    sample.write_capture(q, cap)
    _author_colours(q, [np.full((1, 3), 0.5, np.float32)] * 3, UsdGeom.Tokens.constant)
    c = read_capture(q)
    assert c.colours is None and not any("displayColor" in w for w in c.warnings)


def _textured_mesh_capture(tmp_path, sample, *, face_varying=False, missing=False):
    """A mesh capture whose scan is bound to a UsdPreviewSurface with a texture per frame (inputs:file time-sampled:
    frames 0-1 one image, frames 2-3 its negative); returns (path, st (V, 2), the two images (H, W) in [0, 1]).
    """
    import cv2
    from pxr import UsdShade
    cap = sample.build_capture(points=1500, frames=4, seed=5)
    p = str(tmp_path / "textured_mesh.usda")
    sample.write_capture(p, cap, mesh=True)
    h, w = 64, 96
    yy, xx = np.mgrid[0:h, 0:w]
    img = (0.5 + 0.4 * np.sin(2 * np.pi * xx / w) * np.cos(np.pi * yy / h)).astype(np.float32)
    files = []
    for k, im in enumerate((img, 1.0 - img)):
        f = str(tmp_path / f"skin{k}.png")
        cv2.imwrite(f, np.round(im * 255).astype(np.uint8))
        files.append(f)
    st = Usd.Stage.Open(p)
    mesh = UsdGeom.Mesh(st.GetPrimAtPath("/Capture/scan"))
    uv, _, idx = sample.grid_mesh()
    st_values = (uv + 1.0) / 2.0
    if face_varying:
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.faceVarying)
        pv.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(st_values[idx], np.float32)))
    else:
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
        pv.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(st_values, np.float32)))
    mat = UsdShade.Material.Define(st, "/Capture/skin")
    surf = UsdShade.Shader.Define(st, "/Capture/skin/surface")
    surf.CreateIdAttr("UsdPreviewSurface")
    tex = UsdShade.Shader.Define(st, "/Capture/skin/texture")
    tex.CreateIdAttr("UsdUVTexture")
    reader = UsdShade.Shader.Define(st, "/Capture/skin/st")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set("st")
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
    file_in = tex.CreateInput("file", Sdf.ValueTypeNames.Asset)
    for t in range(4):
        file_in.Set(Sdf.AssetPath(files[t >= 2] + (".gone" if missing and t == 3 else "")), t)
    surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(tex.ConnectableAPI(), "rgb")
    mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(mat)
    st.GetRootLayer().Save()
    return p, st_values, (img, 1.0 - img)


def _at_texel(img, st):
    h, w = img.shape
    x = np.clip(np.round(st[:, 0] * (w - 1)).astype(int), 0, w - 1)
    y = np.clip(np.round((1.0 - st[:, 1]) * (h - 1)).astype(int), 0, h - 1)
    return img[y, x]


@pytest.mark.parametrize("face_varying", [False, True])
def test_a_textured_mesh_scan_takes_each_vertex_colour_from_its_frame_texture(tmp_path, sample, face_varying):
    p, st_values, (img0, img1) = _textured_mesh_capture(tmp_path, sample, face_varying=face_varying)
    c = read_capture(p)
    assert c.colours is not None and [len(x) for x in c.colours] == [len(s) for s in c.scans]
    # the texture is smooth at the vertices' spacing, so the blurred lookup is the texel's to within 8-bit rounding
    # and the blur's trace
    np.testing.assert_allclose(c.colours[0], _at_texel(img0, st_values), atol=0.03)
    np.testing.assert_allclose(c.colours[3], _at_texel(img1, st_values), atol=0.03)     # the later frames' image
    assert np.abs(c.colours[1] - c.colours[2]).mean() > 0.2


def test_a_missing_texture_image_leaves_the_colours_out_with_a_warning(tmp_path, sample):
    p, _, _ = _textured_mesh_capture(tmp_path, sample, missing=True)
    c = read_capture(p)
    assert c.colours is None
    assert any("texture" in w and ".gone" in w and "\n" not in w for w in c.warnings)
