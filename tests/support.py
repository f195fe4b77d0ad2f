"""Helpers the tests share (imported as ``support``; fixtures live in conftest.py)."""
import importlib.util
import os

import numpy as np
from pxr import Usd, UsdGeom, Vt


def usd_validation_errors(path):
    """UsdValidation errors of the file at path."""
    from warpface.usd.validate import usd_validation_errors as v
    return v(Usd.Stage.Open(path))


def write_capture(path, scans, keypoints):
    """A minimal capture (points in cm, /Capture/scan and /Capture/landmarks): scans T arrays (n, 3), keypoints
    (T, K, 3).
    """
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


def crossed_lips():
    """Two lip sheets (cm) that meet only at the mouth corners (|x| >= 2) and cross at the slit: the upper lip's
    free edge sits 1 mm below the lower's. Returns points (V, 3), triangles (F, 3), iBUG outer-lip landmarks
    (49-53 upper, 55-59 lower) and their ids, and each vertex's true lip (+1 upper, -1 lower).
    """
    xs = np.linspace(-2.5, 2.5, 11)
    rows = np.linspace(0.0, 1.0, 6)
    pts, lip, index = [], [], {}
    for side in (1, -1):
        for j, v in enumerate(rows):
            for i, x in enumerate(xs):
                if j == 0 and abs(x) >= 2.0 and side == -1:
                    index[(side, j, i)] = index[(1, 0, i)]          # the corners: one vertex for both lips
                    continue
                y = side * v if j else (-0.1 if side == 1 else 0.1)
                if j == 0 and abs(x) >= 2.0:
                    y = 0.0
                index[(side, j, i)] = len(pts)
                pts.append((x, y, 0.0))
                lip.append(side)
    tris = []
    for side in (1, -1):
        for j in range(5):
            for i in range(10):
                a, b = index[(side, j, i)], index[(side, j, i + 1)]
                c, d = index[(side, j + 1, i)], index[(side, j + 1, i + 1)]
                tris += [(a, b, c), (b, d, c)]
    pts = np.array(pts)
    ids = np.array([49, 50, 51, 52, 53, 55, 56, 57, 58, 59])
    lm = np.array([(x, 0.8, 0.0) for x in (-1.6, -0.8, 0.0, 0.8, 1.6)] + [(x, -0.8, 0.0) for x in (1.6, 0.8, 0.0, -0.8, -1.6)])
    return pts, np.array(tris), lm, ids, np.array(lip)


def run_cli(*args):
    """(exit code, stdout, stderr) of ``python -m warpface ARGS``."""
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-m", "warpface", *args], capture_output=True, text=True)
    return p.returncode, p.stdout, p.stderr


def tracked_scene(points, keypoints, *, triangles=None, topology=None, times=None):
    """A TrackedScene of landmark key points (ids 0..K-1) from arrays: points (T, N, 3), keypoints (T, K, 3)."""
    from warpface import Topology, TrackedKeypoints, TrackedScene
    T, K = keypoints.shape[:2]
    if triangles is not None:
        topology = Topology(np.full(len(triangles), 3, np.int32), np.asarray(triangles, np.int32).ravel())
    kp = TrackedKeypoints(positions=np.asarray(keypoints, np.float32), ids=np.arange(K), origin=["landmark"] * K,
                          valid=np.ones((T, K), bool), confidence=np.ones((T, K), np.float32))
    return TrackedScene(times=np.arange(T, dtype=float) if times is None else times, points=points, topology=topology,
                        keypoints=kp, reference_time=0.0)


def write_face(path, points, counts, indices, landmarks, ids, *, root="/Head", uv=None):
    """A static face with landmarks, as `warpface transfer` targets and `--template` meshes are (cm): the default
    prim ``root`` holds a Mesh 'face' (points (V, 3), counts, indices, optional vertex st (V, 2)) and Points
    'landmarks' (landmarks (L, 3) with ids (L,); None: an empty prim).
    """
    from pxr import Sdf
    st = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageMetersPerUnit(st, 0.01)
    st.SetDefaultPrim(UsdGeom.Xform.Define(st, root).GetPrim())
    m = UsdGeom.Mesh.Define(st, f"{root}/face")
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(counts, np.int32)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(indices, np.int32)))
    if uv is not None:
        pv = UsdGeom.PrimvarsAPI(m.GetPrim()).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                            UsdGeom.Tokens.vertex)
        pv.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(uv, np.float32)))
    p = UsdGeom.Points.Define(st, f"{root}/landmarks")
    if landmarks is not None:
        p.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(landmarks, np.float32)))
        p.CreateIdsAttr(Vt.Int64Array.FromNumpy(np.asarray(ids, np.int64)))
    st.GetRootLayer().Save()


def load_benchmark(name: str):
    """A script of benchmarks/ as a module, for tests that check its measurement on real data."""
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks", f"{name}.py")
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
