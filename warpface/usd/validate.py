"""``warpface check``: UsdValidation plus the geometry rules of the output contract."""
from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom, UsdValidation

from .stage import open_stage

_registry = None


def usd_validation_errors(stage) -> list[str]:
    """Messages of every UsdValidation validator that fails on ``stage``."""
    global _registry
    if _registry is None:
        _registry = UsdValidation.ValidationRegistry()
    ctx = UsdValidation.ValidationContext(_registry.GetOrLoadAllValidators())
    out = []
    for e in ctx.Validate(stage):
        if e.GetType() in (UsdValidation.ValidationErrorType.Error, UsdValidation.ValidationErrorType.Warn):
            out.append(f"UsdValidation {e.GetName()}: {e.GetMessage()}")
    return out


def check_file(path: str, *, tracked: bool = True) -> list[str]:
    """Problems found in ``path`` (empty when clean). With ``tracked``, also the output-contract checks."""
    stage = open_stage(path)
    problems = usd_validation_errors(stage)
    if not tracked:
        return problems
    if not stage.HasAuthoredMetadata(UsdGeom.Tokens.metersPerUnit):
        problems.append("stage: metersPerUnit not authored")
    if not stage.HasAuthoredMetadata(UsdGeom.Tokens.upAxis):
        problems.append("stage: upAxis not authored")
    if not stage.HasAuthoredTimeCodeRange():
        problems.append("stage: start/end time codes not authored")
    dp = stage.GetDefaultPrim()
    if not dp:
        problems.append("stage: no defaultPrim")
        return problems
    root = dp.GetPath()
    cld0 = stage.GetRootLayer().customLayerData.get("warpface") or {}
    if cld0.get("layout") == "per-frame-prims":
        return problems + _check_frame_prims(stage, root) + _check_keypoints_and_provenance(stage, root)
    face = stage.GetPrimAtPath(root.AppendChild("face"))
    if not face or not face.IsA(UsdGeom.PointBased):
        # a file that warpface did not write is most often a capture given to the wrong check
        hint = "" if cld0 else " (no warpface provenance: a capture is checked with `warpface check --capture`)"
        problems.append(f"{root}/face: missing or not PointBased{hint}")
        return problems
    fp = str(face.GetPath())
    pb = UsdGeom.PointBased(face)
    times = pb.GetPointsAttr().GetTimeSamples()
    if not times:
        problems.append(f"{fp}.points: not time-sampled")
        return problems
    n = None
    ext_times = set(pb.GetExtentAttr().GetTimeSamples())
    err = UsdGeom.PrimvarsAPI(face).GetPrimvar("trackingError")
    if not err:
        problems.append(f"{fp}: no primvars:trackingError")
    elif err.GetInterpolation() != UsdGeom.Tokens.vertex:
        problems.append(f"{fp}: primvars:trackingError is {err.GetInterpolation()}, expected vertex")
    for t in times:
        tc = Usd.TimeCode(t)
        pts = np.asarray(pb.GetPointsAttr().Get(tc), np.float32)
        if n is None:
            n = len(pts)
        elif len(pts) != n:
            problems.append(f"{fp}.points: {len(pts)} points at time {t:g}, expected {n}")
        if not np.isfinite(pts).all():
            problems.append(f"{fp}.points: non-finite values at time {t:g}")
        if t not in ext_times:
            problems.append(f"{fp}.extent: no sample at time {t:g}")
        else:
            e = np.asarray(pb.GetExtentAttr().Get(tc), np.float64)
            if len(pts) and not np.allclose(e, [pts.min(0), pts.max(0)], atol=1e-4 * (1 + np.abs(e).max())):
                problems.append(f"{fp}.extent: does not bound the points at time {t:g}")
        if err:
            ev = err.Get(tc)
            if ev is None or len(ev) != n:
                problems.append(f"{fp}.primvars:trackingError: {0 if ev is None else len(ev)} values at time {t:g}, expected {n}")
    if face.IsA(UsdGeom.Mesh):
        m = UsdGeom.Mesh(face)
        if m.GetFaceVertexCountsAttr().GetNumTimeSamples() or m.GetFaceVertexIndicesAttr().GetNumTimeSamples():
            problems.append(f"{fp}: topology is time-sampled, expected static")
        if m.GetSubdivisionSchemeAttr().Get() != UsdGeom.Tokens.none:
            problems.append(f"{fp}.subdivisionScheme: {m.GetSubdivisionSchemeAttr().Get()}, expected none")
        idx = np.asarray(m.GetFaceVertexIndicesAttr().Get(), np.int64)
        if n is not None and len(idx) and idx.max() >= n:
            problems.append(f"{fp}.faceVertexIndices: index {idx.max()} >= {n} points")
    return problems + _check_keypoints_and_provenance(stage, root)


def _check_frame_prims(stage, root) -> list[str]:
    problems = []
    frames = stage.GetPrimAtPath(root.AppendChild("frames"))
    kids = [c for c in frames.GetChildren() if c.IsA(UsdGeom.PointBased)] if frames else []
    if not kids:
        return [f"{root}/frames: no per-frame PointBased prims"]
    n = None
    for c in kids:
        pb = UsdGeom.PointBased(c)
        if pb.GetPointsAttr().GetNumTimeSamples():
            problems.append(f"{c.GetPath()}.points: time-sampled, expected one static frame")
        pts = pb.GetPointsAttr().Get()
        n = len(pts) if n is None else n
        if pts is None or len(pts) != n:
            problems.append(f"{c.GetPath()}.points: {0 if pts is None else len(pts)} points, expected {n}")
        if not pb.GetExtentAttr().HasAuthoredValue():
            problems.append(f"{c.GetPath()}.extent: missing")
        if not UsdGeom.Imageable(c).GetVisibilityAttr().GetNumTimeSamples():
            problems.append(f"{c.GetPath()}.visibility: not animated")
    return problems


def _check_keypoints_and_provenance(stage, root) -> list[str]:
    problems = []
    kp = stage.GetPrimAtPath(root.AppendChild("keypoints"))
    if not kp or not kp.IsA(UsdGeom.Points):
        problems.append(f"{root}/keypoints: missing or not Points")
    else:
        kg = UsdGeom.Points(kp)
        ids = kg.GetIdsAttr().Get()
        origin = kp.GetAttribute("warpface:origin").Get() if kp.GetAttribute("warpface:origin") else None
        kt = kg.GetPointsAttr().GetTimeSamples()
        m = len(kg.GetPointsAttr().Get(Usd.TimeCode(kt[0]))) if kt else 0
        if ids is None or len(ids) != m:
            problems.append(f"{kp.GetPath()}.ids: {0 if ids is None else len(ids)} ids for {m} key points")
        if origin is None or len(origin) != m or not set(origin) <= {"landmark", "added"}:
            problems.append(f"{kp.GetPath()}.warpface:origin: expected {m} of 'landmark'/'added'")
    cld = stage.GetRootLayer().customLayerData.get("warpface")
    if not cld:
        problems.append("customLayerData: no 'warpface' provenance")
    else:
        for k in ("version", "command", "parameters", "iterations"):
            if not isinstance(cld.get(k), str):
                problems.append(f"customLayerData.warpface.{k}: missing or not a string")
    return problems
