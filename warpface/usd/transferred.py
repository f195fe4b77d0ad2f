"""Transfer I/O: reading a static face with landmarks (a target or a template) and writing /Transferred/face."""
from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom

from ..errors import WarpfaceError
from ..geometry import Topology, UVSet
from ..scene import FaceMesh, TrackedScene
from .stage import AtomicStage, check_output_path, int_array, open_stage, vec3f_array
from .tracked import provenance, write_stage_metadata, write_uvs


def read_target(path: str) -> FaceMesh:
    """The default prim's ``face`` (static Mesh or Points) and ``landmarks`` (Points with ids)."""
    stage = open_stage(path)
    root = stage.GetDefaultPrim()
    if not root:
        raise WarpfaceError(f"{path}: no defaultPrim; expected one holding 'face' and 'landmarks'")
    face = stage.GetPrimAtPath(root.GetPath().AppendChild("face"))
    if not face or not face.IsA(UsdGeom.PointBased):
        raise WarpfaceError(f"{path}: no PointBased prim at {root.GetPath()}/face")
    lm = stage.GetPrimAtPath(root.GetPath().AppendChild("landmarks"))
    if not lm or not lm.IsA(UsdGeom.Points):
        raise WarpfaceError(f"{path}: no landmarks (UsdGeomPoints) at {root.GetPath()}/landmarks")
    pts = UsdGeom.PointBased(face).GetPointsAttr().Get(Usd.TimeCode.EarliestTime())
    if pts is None or len(pts) == 0:
        raise WarpfaceError(f"{path}: {face.GetPath()} has no points")
    lp = UsdGeom.Points(lm).GetPointsAttr().Get(Usd.TimeCode.EarliestTime())
    ids = UsdGeom.Points(lm).GetIdsAttr().Get()
    if lp is None or len(lp) == 0:
        raise WarpfaceError(f"{path}: {lm.GetPath()} has no points")
    if ids is None or len(ids) != len(lp):
        raise WarpfaceError(f"{path}: {lm.GetPath()}.ids must name each of its {len(lp)} landmarks")
    topology = uvs = None
    if face.IsA(UsdGeom.Mesh):
        m = UsdGeom.Mesh(face)
        topology = Topology(np.asarray(m.GetFaceVertexCountsAttr().Get(), np.int32),
                            np.asarray(m.GetFaceVertexIndicesAttr().Get(), np.int32))
        st = UsdGeom.PrimvarsAPI(face).GetPrimvar("st")
        if st and st.HasAuthoredValue():
            uvs = UVSet(np.asarray(st.Get(), np.float32), str(st.GetInterpolation()),
                        np.asarray(st.GetIndices(), np.int32) if st.IsIndexed() else None)
    return FaceMesh(points=np.asarray(pts, np.float32), landmarks=np.asarray(lp, np.float32),
                    ids=np.asarray(ids, np.int64), topology=topology, uvs=uvs,
                    meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)))


def write_transferred(path: str, points: np.ndarray, times: np.ndarray, target: FaceMesh, source: TrackedScene, *,
                      inputs: tuple, command: str, version: str, parameters: str, normals=None) -> None:
    """Points (T, V, 3) at ``times`` as /Transferred/face, with the target's topology and UVs."""
    check_output_path(path, *inputs)
    with AtomicStage(path) as out:
        stage = out.stage
        root = UsdGeom.Xform.Define(stage, "/Transferred")
        write_stage_metadata(stage, meters_per_unit=source.meters_per_unit, up_axis=source.up_axis,
                             tcps=source.time_codes_per_second, fps=source.frames_per_second,
                             start=times[0], end=times[-1], default_prim=root.GetPrim())
        if target.topology is not None:
            face = UsdGeom.Mesh.Define(stage, "/Transferred/face")
            face.CreateFaceVertexCountsAttr(int_array(target.topology.counts, "faceVertexCounts"))
            face.CreateFaceVertexIndicesAttr(int_array(target.topology.indices, "faceVertexIndices"))
            face.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            if target.uvs is not None:
                write_uvs(face, target.uvs)
            face.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        else:
            face = UsdGeom.Points.Define(stage, "/Transferred/face")
        pa, ea = face.GetPointsAttr(), face.CreateExtentAttr()
        for f, t in enumerate(times):
            arr = vec3f_array(points[f], "transferred points")
            pa.Set(arr, Usd.TimeCode(float(t)))
            ea.Set(UsdGeom.PointBased.ComputeExtent(arr), Usd.TimeCode(float(t)))
            if normals is not None and target.topology is not None:
                face.GetNormalsAttr().Set(vec3f_array(normals[f], "normals"), Usd.TimeCode(float(t)))
        stage.GetRootLayer().customLayerData = {"warpface": provenance(version, command, parameters, [])}
        out.commit()
