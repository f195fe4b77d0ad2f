"""Writing and reading tracked results: the output contract of docs/usd-contract.md."""
from __future__ import annotations

import json

import numpy as np
from pxr import Sdf, Usd, UsdGeom, Vt

from ..capture import Capture, TrackResult
from ..errors import WarpfaceError
from ..heatmap import heat_colors
from .stage import AtomicStage, check_output_path, float_array, int_array, open_stage, vec3f_array

ROOT = "/Tracked"
FACE = "/Tracked/face"
KEYPOINTS = "/Tracked/keypoints"


def write_stage_metadata(stage, *, meters_per_unit, up_axis, tcps, fps, start, end, default_prim):
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if str(up_axis).upper() == "Z" else UsdGeom.Tokens.y)
    stage.SetTimeCodesPerSecond(tcps)
    stage.SetFramesPerSecond(fps)
    stage.SetStartTimeCode(float(start))
    stage.SetEndTimeCode(float(end))
    stage.SetDefaultPrim(default_prim)


def provenance(version: str, command: str, parameters: str, iterations: list, extra: dict | None = None) -> dict:
    """customLayerData['warpface']: every value a string, so DCCs and validators take it as plain metadata."""
    d = {"version": version, "command": command, "parameters": parameters,
         "iterations": json.dumps(iterations)}
    for k, v in (extra or {}).items():
        d[k] = v if isinstance(v, str) else json.dumps(v)
    return d


def write_tracked(path: str, result: TrackResult, capture: Capture, *, command: str, version: str,
                  heatmap_max: float, normals: np.ndarray | None = None, extra: dict | None = None) -> None:
    """Write ``result`` to ``path`` atomically (temporary file, then rename). heatmap_max in stage units.

    result.points (T, N, 3), result.error (T, N); normals (T, N, 3) for a Mesh."""
    check_output_path(path, capture.path)
    T, N, _ = result.points.shape
    if result.error.shape != (T, N):
        raise ValueError(f"error field has shape {result.error.shape}, expected {(T, N)}")
    with AtomicStage(path) as out:
        stage = out.stage
        root = UsdGeom.Xform.Define(stage, ROOT)
        write_stage_metadata(stage, meters_per_unit=capture.meters_per_unit, up_axis=capture.up_axis,
                             tcps=capture.time_codes_per_second, fps=capture.frames_per_second,
                             start=result.times[0], end=result.times[-1], default_prim=root.GetPrim())
        if result.topology is not None:
            face = UsdGeom.Mesh.Define(stage, FACE)
            face.CreateFaceVertexCountsAttr(int_array(result.topology.counts, "faceVertexCounts"))
            face.CreateFaceVertexIndicesAttr(int_array(result.topology.indices, "faceVertexIndices"))
            face.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            nattr = face.CreateNormalsAttr()
            face.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        else:
            face = UsdGeom.Points.Define(stage, FACE)
            face.CreateWidthsAttr(Vt.FloatArray([float(_point_width(result.points[0]))]))
            face.SetWidthsInterpolation(UsdGeom.Tokens.constant)
            nattr = None
        pv = UsdGeom.PrimvarsAPI(face.GetPrim())
        err = pv.CreatePrimvar("trackingError", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
        err.GetAttr().SetMetadata("documentation", "distance to the nearest scan point of the frame, stage units")
        col = face.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
        pattr, eattr = face.GetPointsAttr(), face.CreateExtentAttr()
        for ti, t in enumerate(result.times):
            tc = Usd.TimeCode(float(t))
            pts = vec3f_array(result.points[ti], "tracked points")
            pattr.Set(pts, tc)
            eattr.Set(UsdGeom.PointBased.ComputeExtent(pts), tc)
            err.Set(float_array(result.error[ti], "trackingError"), tc)
            col.Set(vec3f_array(heat_colors(result.error[ti], heatmap_max), "displayColor"), tc)
            if nattr is not None and normals is not None:
                nattr.Set(vec3f_array(normals[ti], "normals"), tc)

        kp = UsdGeom.Points.Define(stage, KEYPOINTS)
        M = result.keypoints.shape[1]
        kp.CreateIdsAttr(Vt.Int64Array.FromNumpy(np.ascontiguousarray(result.keypoint_ids, np.int64)))
        kp.CreateWidthsAttr(Vt.FloatArray([float(_point_width(result.points[0]) * 8)]))
        kp.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        kp.GetPrim().CreateAttribute("warpface:origin", Sdf.ValueTypeNames.StringArray, custom=True,
                                     variability=Sdf.VariabilityUniform).Set(Vt.StringArray(list(result.keypoint_origin)))
        conf = UsdGeom.PrimvarsAPI(kp.GetPrim()).CreatePrimvar("confidence", Sdf.ValueTypeNames.FloatArray,
                                                               UsdGeom.Tokens.vertex)
        kpa, kpe = kp.GetPointsAttr(), kp.CreateExtentAttr()
        for ti, t in enumerate(result.times):
            tc = Usd.TimeCode(float(t))
            pts = vec3f_array(result.keypoints[ti], "key points")
            kpa.Set(pts, tc)
            kpe.Set(UsdGeom.PointBased.ComputeExtent(pts), tc)
            conf.Set(float_array(result.keypoint_valid[ti].astype(np.float32), "confidence"), tc)
        if M == 0:
            raise WarpfaceError("no key points to write")
        stage.GetRootLayer().customLayerData = {"warpface": provenance(version, command, result.settings_json,
                                                                        result.iterations, extra)}
        out.commit()


def _point_width(points: np.ndarray) -> float:
    ext = np.ptp(points, axis=0)
    area = float(np.sort(ext)[-2:].prod()) if len(points) > 1 else 1.0
    return max(np.sqrt(area / max(len(points), 1)), 1e-6)


def read_tracked(path: str) -> dict:
    """Read a ``warpface usd`` result: times (T,), points (T, N, 3), topology or None, keypoints (T, M, 3),
    keypoint_ids (M,), keypoint_origin (M,), and stage metadata. Raises WarpfaceError when it is not one."""
    stage = open_stage(path)
    face = stage.GetPrimAtPath(FACE)
    if not face or not face.IsA(UsdGeom.PointBased):
        raise WarpfaceError(f"{path}: no {FACE}; this is not a tracked result (run `warpface usd` on the capture first)")
    kp = stage.GetPrimAtPath(KEYPOINTS)
    if not kp or not kp.IsA(UsdGeom.Points) or not kp.GetAttribute("warpface:origin").HasAuthoredValue():
        raise WarpfaceError(f"{path}: no {KEYPOINTS} with warpface:origin; this is not a tracked result "
                            f"(run `warpface usd` on the capture first)")
    pattr = UsdGeom.PointBased(face).GetPointsAttr()
    times = np.array(pattr.GetTimeSamples(), np.float64)
    if len(times) == 0:
        raise WarpfaceError(f"{path}: {FACE}.points has no time samples")
    points = np.stack([np.asarray(pattr.Get(Usd.TimeCode(t)), np.float32) for t in times])
    kattr = UsdGeom.Points(kp).GetPointsAttr()
    keypoints = np.stack([np.asarray(kattr.Get(Usd.TimeCode(t)), np.float32) for t in times])
    topo = None
    if face.IsA(UsdGeom.Mesh):
        m = UsdGeom.Mesh(face)
        topo = (np.asarray(m.GetFaceVertexCountsAttr().Get(), np.int32), np.asarray(m.GetFaceVertexIndicesAttr().Get(), np.int32))
    cld = stage.GetRootLayer().customLayerData.get("warpface", {})
    ref_time = float(cld.get("referenceTime", times[0]))
    return dict(times=times, points=points, topology=topo, keypoints=keypoints, reference_time=ref_time,
                keypoint_ids=np.asarray(UsdGeom.Points(kp).GetIdsAttr().Get(), np.int64),
                keypoint_origin=list(kp.GetAttribute("warpface:origin").Get()),
                meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)), up_axis=str(UsdGeom.GetStageUpAxis(stage)),
                time_codes_per_second=float(stage.GetTimeCodesPerSecond()),
                frames_per_second=float(stage.GetFramesPerSecond()))
