"""Capture cameras in USD: intrinsics and extrinsics round trip, images relative to the layer, bad cameras."""
import os

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom

from warpface.cameras import camera_rig
from warpface.errors import WarpfaceError
from warpface.usd.cameras import define_camera, find_views


def _stage(path):
    st = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageMetersPerUnit(st, 0.01)
    UsdGeom.Xform.Define(st, "/Capture")
    return st


def test_round_trip_fixed_and_moving_rig(tmp_path):
    path = str(tmp_path / "cams.usda")
    st = _stage(path)
    rig = camera_rig((1.0, 2.0, 0.0), 10.0, 60.0, yaws_deg=(-20, 25), image_size=(640, 480))
    rig[1].distortion = np.array([0.01, -0.002, 0.0, 0.0, 0.0])
    times = [0.0, 1.0, 2.0]
    define_camera(st, "/Capture/cameras/a", [rig[0]] * 3, times, ["img/a0.png", "img/a1.png", "img/a2.png"])
    moving = []
    for k in range(3):
        c = camera_rig((1.0 + k, 2.0, 0.0), 10.0, 60.0 + 5 * k, yaws_deg=(25 + 3 * k,), image_size=(640, 480))[0]
        c.distortion = rig[1].distortion
        c.K = rig[1].K          # intrinsics are static; only the pose moves
        moving.append(c)
    define_camera(st, "/Capture/cameras/b", moving, times, ["img/b0.png", None, "img/b2.png"])
    st.GetRootLayer().Save()
    views = find_views(Usd.Stage.Open(path), path, "/Capture", times)
    assert [v.name for v in views] == ["a", "b"]
    X = np.random.default_rng(0).uniform(-5, 5, (20, 3))
    for v, cams in zip(views, ([rig[0]] * 3, moving)):
        for got, want in zip(v.cameras, cams):
            np.testing.assert_allclose(got.K, want.K, atol=1e-9)
            np.testing.assert_allclose(got.project(X)[0], want.project(X)[0], atol=1e-3)
            assert got.image_size == (640, 480)
    np.testing.assert_allclose(views[1].cameras[0].distortion, rig[1].distortion)
    assert views[0].images[1] == os.path.join(str(tmp_path), "img", "a1.png")
    assert views[1].images[1] is None
    # the fixed rig is authored once, the moving one per time
    st = Usd.Stage.Open(path)
    a = UsdGeom.Xformable(st.GetPrimAtPath("/Capture/cameras/a")).GetOrderedXformOps()
    b = UsdGeom.Xformable(st.GetPrimAtPath("/Capture/cameras/b")).GetOrderedXformOps()
    assert [op.GetOpType() for op in a] == [UsdGeom.XformOp.TypeTranslate, UsdGeom.XformOp.TypeOrient]
    assert a[0].GetNumTimeSamples() == 0 and b[0].GetNumTimeSamples() == 3


def test_lens_attributes_alone_are_enough(tmp_path):
    """A camera from another tool: lens attributes and an image size, no exact K."""
    path = str(tmp_path / "lens.usda")
    st = _stage(path)
    cam = UsdGeom.Camera.Define(st, "/Capture/cam")
    cam.GetFocalLengthAttr().Set(50.0)
    cam.GetHorizontalApertureAttr().Set(36.0)
    cam.GetVerticalApertureAttr().Set(24.0)
    cam.GetHorizontalApertureOffsetAttr().Set(0.36)
    cam.GetPrim().CreateAttribute("warpface:image", __import__("pxr").Sdf.ValueTypeNames.String).Set("x.png", 0.0)
    cam.GetPrim().CreateAttribute("warpface:intrinsics:imageSize", __import__("pxr").Sdf.ValueTypeNames.Int2).Set(Gf.Vec2i(1200, 800))
    st.GetRootLayer().Save()
    v = find_views(Usd.Stage.Open(path), path, "/Capture", [0.0])[0]
    K = v.cameras[0].K
    assert K[0, 0] == pytest.approx(50.0 * 1200 / 36.0) and K[1, 1] == pytest.approx(50.0 * 800 / 24.0)
    assert K[0, 2] == pytest.approx(600 - 0.36 * 1200 / 36.0)


def test_camera_without_intrinsics_is_a_one_line_error(tmp_path):
    path = str(tmp_path / "bad.usda")
    st = _stage(path)
    cam = UsdGeom.Camera.Define(st, "/Capture/cam")
    cam.GetPrim().CreateAttribute("warpface:image", __import__("pxr").Sdf.ValueTypeNames.String).Set("x.png", 0.0)
    cam.GetPrim().CreateAttribute("warpface:intrinsics:imageSize", __import__("pxr").Sdf.ValueTypeNames.Int2).Set(Gf.Vec2i(64, 64))
    st.GetRootLayer().Save()
    with pytest.raises(WarpfaceError) as e:
        find_views(Usd.Stage.Open(path), path, "/Capture", [0.0])
    msg = str(e.value)
    assert "/Capture/cam" in msg and "intrinsics" in msg and path in msg and "\n" not in msg
