"""A minimal capture writer for tests (points in cm, /Capture/scan and /Capture/landmarks)."""
import numpy as np
from pxr import Usd, UsdGeom, Vt


def write(path, scans, keypoints):
    st = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageMetersPerUnit(st, 0.01)
    st.SetStartTimeCode(0)
    st.SetEndTimeCode(len(scans) - 1)
    st.SetDefaultPrim(UsdGeom.Xform.Define(st, "/Capture").GetPrim())
    scan = UsdGeom.Points.Define(st, "/Capture/scan")
    lm = UsdGeom.Points.Define(st, "/Capture/landmarks")
    for t, (s, k) in enumerate(zip(scans, keypoints)):
        assert s.ndim == 2 and s.shape[1] == 3 and k.ndim == 2 and k.shape[1] == 3
        scan.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(s, np.float32)), t)
        lm.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(k, np.float32)), t)
    st.GetRootLayer().Save()
