"""Writing and reading tracked results: the output contract of docs/usd-contract.md."""
from __future__ import annotations

import json
import os
import shutil
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from ..capture import Capture
from ..errors import WarpfaceError
from ..geometry import Topology, UVSet, surface_spacing
from ..heatmap import heat_colors
from ..scene import TrackedScene
from ..settings import LAYOUTS, settings_json
from ..tracking import HeadMotion, IterationRecord, TrackedKeypoints, TrackResult
from .stage import AtomicStage, check_output_path, float_array, int_array, open_stage, vec3f_array

ROOT = "/Tracked"
FACE = "/Tracked/face"
KEYPOINTS = "/Tracked/keypoints"
FRAMES = "/Tracked/frames"
HEAD = "/Tracked/head"


def write_stage_metadata(stage, *, meters_per_unit, up_axis, tcps, fps, start, end, default_prim):
    """Units, up axis, time codes and the default prim of an output stage."""
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if str(up_axis).upper() == "Z" else UsdGeom.Tokens.y)
    stage.SetTimeCodesPerSecond(tcps)
    stage.SetFramesPerSecond(fps)
    stage.SetStartTimeCode(float(start))
    stage.SetEndTimeCode(float(end))
    stage.SetDefaultPrim(default_prim)


def provenance(version: str, command: str, parameters: str, iterations: list, extra: dict | None = None) -> dict:
    """customLayerData['warpface']: every value a string, so DCCs and validators take it as plain metadata.
    iterations: IterationRecord rows.
    """
    d = {"version": version, "command": command, "parameters": parameters,
         "iterations": json.dumps([r.to_dict() for r in iterations])}
    for k, v in (extra or {}).items():
        d[k] = v if isinstance(v, str) else json.dumps(v)
    return d


def _define_face(stage, path, result):
    """The face prim at ``path``: a Mesh with the reference topology, or Points. Returns (prim schema, has normals)."""
    if result.topology is not None:
        face = UsdGeom.Mesh.Define(stage, path)
        face.CreateFaceVertexCountsAttr(int_array(result.topology.counts, "faceVertexCounts"))
        face.CreateFaceVertexIndicesAttr(int_array(result.topology.indices, "faceVertexIndices"))
        face.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        face.CreateNormalsAttr()
        face.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        if result.uvs is not None:
            write_uvs(face, result.uvs)
    else:
        face = UsdGeom.Points.Define(stage, path)
        face.CreateWidthsAttr(Vt.FloatArray([float(_point_width(result.points[0]))]))
        face.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    pv = UsdGeom.PrimvarsAPI(face.GetPrim())
    err = pv.CreatePrimvar("trackingError", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
    err.GetAttr().SetMetadata("documentation", "distance to the nearest scan point of the frame, stage units")
    face.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
    face.CreateExtentAttr()
    return face


def write_uvs(face, uvs: UVSet) -> None:
    """primvars:st of a Mesh from uvs (values (U, 2))."""
    st = UsdGeom.PrimvarsAPI(face.GetPrim()).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                             uvs.interpolation)
    vals = np.asarray(uvs.values, np.float32)
    if vals.ndim != 2 or vals.shape[1] != 2:
        raise ValueError(f"st: expected shape (n, 2), got {vals.shape}")
    st.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(vals)))
    if uvs.indices is not None:
        st.SetIndices(int_array(uvs.indices, "st indices"))


def _heat_colours(error: np.ndarray, heatmap_max: float):
    """Every frame's heat-map colours, in frame order: T arrays (N, 3) float32 for error (T, N), heatmap_max in its
    units.

    On a host with four cores or more a block of frames at a time is computed on threads before those frames are
    authored (numpy's loops release the interpreter lock), so a long take never holds more than a block of colours;
    with fewer cores the threads only contend, and each frame's are made as it is written.
    """
    workers = min(8, (os.cpu_count() or 1) // 2, len(error))
    if workers < 2:
        for e in error:
            yield heat_colors(e, heatmap_max)
        return
    block = 4 * workers
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for a in range(0, len(error), block):
            yield from pool.map(lambda e: heat_colors(e, heatmap_max), error[a:a + block])


def _face_sample(face, result, ti, tc, colours, normals):
    """Author frame ti of the result on ``face`` at time code tc (points, extent, error, colours (N, 3), normals)."""
    pts = vec3f_array(result.points[ti], "tracked points")
    face.GetPointsAttr().Set(pts, tc)
    face.GetExtentAttr().Set(UsdGeom.PointBased.ComputeExtent(pts), tc)
    pv = UsdGeom.PrimvarsAPI(face.GetPrim())
    pv.GetPrimvar("trackingError").Set(float_array(result.error[ti], "trackingError"), tc)
    face.GetDisplayColorPrimvar().Set(vec3f_array(colours, "displayColor"), tc)
    if normals is not None and face.GetPrim().IsA(UsdGeom.Mesh):
        UsdGeom.Mesh(face.GetPrim()).GetNormalsAttr().Set(vec3f_array(normals[ti], "normals"), tc)
    if result.tracked is not None:
        face.GetPrim().CreateAttribute("warpface:tracked", Sdf.ValueTypeNames.Bool, custom=True).Set(
            bool(result.tracked[ti]), tc)


def write_tracked(path: str, result: TrackResult, capture: Capture, *, command: str, version: str,
                  heatmap_max: float, normals: np.ndarray | None = None, extra: dict | None = None,
                  layout: str = "single", include_scan: bool = False) -> None:
    """Write ``result`` to ``path`` atomically (temporary file, then rename). heatmap_max in stage units.

    result.points (T, N, 3), result.error (T, N); normals (T, N, 3) for a Mesh.
    layout: 'single' (one animated /Tracked/face), 'per-frame-prims' (/Tracked/frames/f0000... static prims with
    animated visibility, for Maya's native importer) or 'clips' (per-frame layers in OUT_clips/, stitched into
    /Tracked/face with value clips, for long captures).
    include_scan: reference the capture's scan prim as /Tracked/scan (a relative path to the input), for overlays.
    """
    if layout not in LAYOUTS:
        raise WarpfaceError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    check_output_path(path, capture.path)
    T, N, _ = result.points.shape
    if result.error.shape != (T, N):
        raise ValueError(f"error field has shape {result.error.shape}, expected {(T, N)}")
    clip_dir = None
    try:
        if layout == "clips":
            clip_dir = _write_clips(path, result, capture, heatmap_max, normals)
        with AtomicStage(path) as out:
            stage = out.stage
            root = UsdGeom.Xform.Define(stage, ROOT)
            write_stage_metadata(stage, meters_per_unit=capture.meters_per_unit, up_axis=capture.up_axis,
                                 tcps=capture.time_codes_per_second, fps=capture.frames_per_second,
                                 start=result.times[0], end=result.times[-1], default_prim=root.GetPrim())
            if layout == "single":
                face = _define_face(stage, FACE, result)
                colours = _heat_colours(result.error, heatmap_max)
                for ti, (t, col) in enumerate(zip(result.times, colours)):
                    _face_sample(face, result, ti, Usd.TimeCode(float(t)), col, normals)
            elif layout == "per-frame-prims":
                UsdGeom.Scope.Define(stage, FRAMES)
                colours = _heat_colours(result.error, heatmap_max)
                for ti, (t, col) in enumerate(zip(result.times, colours)):
                    face = _define_face(stage, f"{FRAMES}/f{ti:04d}", result)
                    _face_sample(face, result, ti, Usd.TimeCode.Default(), col, normals)
                    vis = face.CreateVisibilityAttr()
                    for tj, u in enumerate(result.times):
                        vis.Set(UsdGeom.Tokens.inherited if tj == ti else UsdGeom.Tokens.invisible, Usd.TimeCode(float(u)))
            else:
                face = _define_face(stage, FACE, result)
                clips = Usd.ClipsAPI(face.GetPrim())
                rel = os.path.basename(clip_dir)
                clips.SetClipAssetPaths(Sdf.AssetPathArray([f"./{rel}/frame_{ti:04d}.usdc" for ti in range(T)]))
                clips.SetClipPrimPath(FACE)
                clips.SetClipActive(Vt.Vec2dArray([(float(t), float(ti)) for ti, t in enumerate(result.times)]))
                clips.SetClipTimes(Vt.Vec2dArray([(float(t), float(t)) for t in result.times]))
            if include_scan:
                scan = stage.DefinePrim(f"{ROOT}/scan")
                rel = os.path.relpath(os.path.abspath(capture.path), os.path.dirname(os.path.abspath(path)))
                scan.GetReferences().AddReference("./" + rel.replace(os.sep, "/") if not rel.startswith("..") else rel,
                                                  Sdf.Path(capture.scan_prim))
            _write_keypoints(stage, result)
            if result.head is not None:
                _write_head(stage, result)
            stage.GetRootLayer().customLayerData = {"warpface": provenance(
                version, command, settings_json(result.settings), result.iterations,
                {**(extra or {}), "layout": layout})}
            out.commit()
    except BaseException:
        if clip_dir and os.path.isdir(clip_dir):
            shutil.rmtree(clip_dir, ignore_errors=True)
        raise


def _write_clips(path, result, capture, heatmap_max, normals) -> str:
    """Per-frame clip layers in ``<stem>_clips/`` beside path, written to a temporary folder and renamed."""
    stem = os.path.splitext(os.path.abspath(path))[0]
    final = f"{stem}_clips"
    tmp = f"{final}.{os.getpid()}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    colours = _heat_colours(result.error, heatmap_max)
    for ti, (t, col) in enumerate(zip(result.times, colours)):
        st = Usd.Stage.CreateNew(os.path.join(tmp, f"frame_{ti:04d}.usdc"))
        UsdGeom.SetStageMetersPerUnit(st, capture.meters_per_unit)
        st.SetTimeCodesPerSecond(capture.time_codes_per_second)
        st.SetStartTimeCode(float(t))
        st.SetEndTimeCode(float(t))
        face = UsdGeom.Mesh.Define(st, FACE) if result.topology is not None else UsdGeom.Points.Define(st, FACE)
        face.CreateExtentAttr()
        if result.topology is not None:
            face.CreateNormalsAttr()
        pv = UsdGeom.PrimvarsAPI(face.GetPrim())
        pv.CreatePrimvar("trackingError", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
        face.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
        _face_sample(face, result, ti, Usd.TimeCode(float(t)), col, normals)
        st.GetRootLayer().Save()
        del st
    if os.path.isdir(final):
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def _write_head(stage, result):
    """/Tracked/head: an Xform carrying the rigid head motion (parent props or cameras to it in a DCC)."""
    head = UsdGeom.Xform.Define(stage, HEAD)
    op = head.AddTransformOp()
    for ti, t in enumerate(result.times):
        m = Gf.Matrix4d(1.0)
        R, tr = result.head.rotation[ti], result.head.translation[ti]
        for i in range(3):
            for j in range(3):
                m[i, j] = float(R[j, i])       # USD multiplies row vectors: p' = p M
            m[3, i] = float(tr[i])
        op.Set(m, Usd.TimeCode(float(t)))


def _write_keypoints(stage, result):
    kp = UsdGeom.Points.Define(stage, KEYPOINTS)
    k = result.keypoints
    if k.count == 0:
        raise WarpfaceError("no key points to write")
    kp.CreateIdsAttr(Vt.Int64Array.FromNumpy(np.ascontiguousarray(k.ids, np.int64)))
    kp.CreateWidthsAttr(Vt.FloatArray([float(_point_width(result.points[0]) * 8)]))
    kp.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    kp.GetPrim().CreateAttribute("warpface:origin", Sdf.ValueTypeNames.StringArray, custom=True,
                                 variability=Sdf.VariabilityUniform).Set(Vt.StringArray(list(k.origin)))
    conf = UsdGeom.PrimvarsAPI(kp.GetPrim()).CreatePrimvar("confidence", Sdf.ValueTypeNames.FloatArray,
                                                           UsdGeom.Tokens.vertex)
    kpa, kpe = kp.GetPointsAttr(), kp.CreateExtentAttr()
    for ti, t in enumerate(result.times):
        tc = Usd.TimeCode(float(t))
        pts = vec3f_array(k.positions[ti], "key points")
        kpa.Set(pts, tc)
        kpe.Set(UsdGeom.PointBased.ComputeExtent(pts), tc)
        conf.Set(float_array(np.asarray(k.confidence[ti], np.float32), "confidence"), tc)


def _point_width(points: np.ndarray) -> float:
    """A point's display width: the sample's spacing."""
    return max(surface_spacing(points), 1e-6)


def read_tracked(path: str) -> TrackedScene:
    """Read a ``warpface usd`` result. Raises WarpfaceError naming the file when it is not one."""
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
    cld = stage.GetRootLayer().customLayerData.get("warpface", {})
    try:
        iterations = [IterationRecord.from_dict(r) for r in json.loads(cld.get("iterations", "[]"))]
    except (ValueError, TypeError):
        iterations = []
    return TrackedScene(times=times, points=_samples(pattr, times), topology=_topology(face),
                        keypoints=_read_keypoints(kp, times), reference_time=float(cld.get("referenceTime", times[0])),
                        head=_read_head(stage, times), error=_primvar_samples(face, "trackingError", times),
                        iterations=iterations, provenance={k: str(v) for k, v in cld.items()},
                        meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)),
                        up_axis=str(UsdGeom.GetStageUpAxis(stage)),
                        time_codes_per_second=float(stage.GetTimeCodesPerSecond()),
                        frames_per_second=float(stage.GetFramesPerSecond()))


def _samples(attr, times) -> np.ndarray:
    """(T, n, ...) float32 values of an array attribute at each time code."""
    return np.stack([np.asarray(attr.Get(Usd.TimeCode(float(t))), np.float32) for t in times])


def _primvar_samples(prim, name, times) -> np.ndarray | None:
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
    return _samples(pv.GetAttr(), times) if pv and pv.HasAuthoredValue() else None


def _topology(face) -> Topology | None:
    if not face.IsA(UsdGeom.Mesh):
        return None
    m = UsdGeom.Mesh(face)
    return Topology(np.asarray(m.GetFaceVertexCountsAttr().Get(), np.int32),
                    np.asarray(m.GetFaceVertexIndicesAttr().Get(), np.int32))


def _read_keypoints(kp, times) -> TrackedKeypoints:
    positions = _samples(UsdGeom.Points(kp).GetPointsAttr(), times)
    conf = _primvar_samples(kp, "confidence", times)
    if conf is None:
        conf = np.ones(positions.shape[:2], np.float32)
    return TrackedKeypoints(positions=positions, ids=np.asarray(UsdGeom.Points(kp).GetIdsAttr().Get(), np.int64),
                            origin=list(kp.GetAttribute("warpface:origin").Get()), valid=conf > 0, confidence=conf)


def _read_head(stage, times) -> HeadMotion | None:
    hp = stage.GetPrimAtPath(HEAD)
    if not (hp and hp.IsA(UsdGeom.Xform)):
        return None
    xf = UsdGeom.Xformable(hp)
    mats = [np.array(xf.GetLocalTransformation(Usd.TimeCode(float(t))), np.float64) for t in times]
    return HeadMotion(np.stack([m[:3, :3].T for m in mats]), np.stack([m[3, :3] for m in mats]))
