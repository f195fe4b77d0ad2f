"""USD side of the virtual scanner: read an animated mesh, write a capture with cameras, images and the truth."""
from __future__ import annotations

import os
import shutil

import numpy as np
from pxr import Usd, UsdGeom, Vt

from ..errors import WarpfaceError
from ..frames import select_times
from .cameras import define_camera
from .stage import AtomicStage, open_stage, vec3f_array

__all__ = ["read_animated_mesh", "write_synthetic"]

LANDMARK_VERTICES_ATTR = "warpface:landmarkVertices"


def read_animated_mesh(path: str, *, mesh_prim: str | None = None, frames: str | None = None) -> dict:
    """An animated Mesh: the given prim, else the only Mesh with time-sampled points or blend shapes driven by a
    UsdSkel animation (``blendShapeWeights`` time samples; points = rest + sum of weight x offsets).

    Returns dict(times (T,), vertices (T, V, 3) float32, counts, indices, prim, meters_per_unit, up_axis, fps, tcps,
    landmark_vertices (L,) int64 or None from ``warpface:landmarkVertices``).
    """
    stage = open_stage(path)
    if mesh_prim:
        prim = stage.GetPrimAtPath(mesh_prim)
        if not prim or not prim.IsA(UsdGeom.Mesh):
            raise WarpfaceError(f"{path}: {mesh_prim} is not a Mesh prim")
    else:
        meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)
                  and (UsdGeom.Mesh(p).GetPointsAttr().GetNumTimeSamples() > 1 or _blend_shape_animation(p) is not None)]
        if len(meshes) != 1:
            raise WarpfaceError(f"{path}: expected one Mesh with time-sampled points or animated blend shapes, "
                                f"found {len(meshes)} (--mesh-prim chooses one)")
        prim = meshes[0]
    mesh = UsdGeom.Mesh(prim)
    blend = _blend_shape_animation(prim) if mesh.GetPointsAttr().GetNumTimeSamples() <= 1 else None
    times = np.array(blend[0] if blend is not None else mesh.GetPointsAttr().GetTimeSamples(), np.float64)
    if len(times) < 1:
        raise WarpfaceError(f"{path}: {prim.GetPath()}.points has no time samples and no animated blend shapes")
    try:
        times = times[select_times(times, frames)]
    except ValueError as e:
        raise WarpfaceError(f"--frames: {e}") from None
    if blend is not None:
        verts = [_blend(prim, blend[1], t, path) for t in times]
    else:
        verts = [np.asarray(mesh.GetPointsAttr().Get(Usd.TimeCode(t)), np.float32).reshape(-1, 3) for t in times]
    if len({len(v) for v in verts}) != 1:
        raise WarpfaceError(f"{path}: {prim.GetPath()} changes its point count over time; the scanner needs a "
                            f"fixed topology")
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), np.int32)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), np.int32)
    if counts.sum() != len(indices) or (len(indices) and indices.max() >= len(verts[0])):
        raise WarpfaceError(f"{path}: {prim.GetPath()} topology does not match its {len(verts[0])} points")
    lv = prim.GetAttribute(LANDMARK_VERTICES_ATTR)
    lmv = np.asarray(lv.Get(), np.int64) if lv and lv.HasAuthoredValue() else None
    return dict(times=times, vertices=np.stack(verts), counts=counts, indices=indices, prim=str(prim.GetPath()),
                meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)), up_axis=str(UsdGeom.GetStageUpAxis(stage)),
                fps=float(stage.GetFramesPerSecond()), tcps=float(stage.GetTimeCodesPerSecond()), landmark_vertices=lmv)


def _blend_shape_animation(prim):
    """(weight time samples, SkelAnimation prim) when the mesh is bound to blend shapes driven by a SkelAnimation
    (UsdSkel: the mesh's skel:blendShapes and skel:blendShapeTargets, the bound skeleton's animationSource).
    """
    from pxr import UsdSkel
    binding = UsdSkel.BindingAPI(prim)
    if not binding.GetBlendShapeTargetsRel().GetTargets():
        return None
    skel = binding.GetInheritedSkeleton()
    anim = UsdSkel.BindingAPI(skel.GetPrim()).GetInheritedAnimationSource() if skel else None
    if not anim or not anim.IsA(UsdSkel.Animation):
        anim = binding.GetInheritedAnimationSource()
    if not anim or not anim.IsA(UsdSkel.Animation):
        return None
    times = UsdSkel.Animation(anim).GetBlendShapeWeightsAttr().GetTimeSamples()
    return (times, anim) if len(times) else None


def _blend(prim, anim_prim, t, path) -> np.ndarray:
    """Rest points plus the weighted blend-shape offsets at time t: (V, 3) float32."""
    from pxr import UsdSkel
    stage = prim.GetStage()
    rest = np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get(), np.float64).reshape(-1, 3)
    binding = UsdSkel.BindingAPI(prim)
    names = list(binding.GetBlendShapesAttr().Get() or [])
    targets = binding.GetBlendShapeTargetsRel().GetTargets()
    anim = UsdSkel.Animation(anim_prim)
    anim_names = list(anim.GetBlendShapesAttr().Get() or [])
    weights = np.asarray(anim.GetBlendShapeWeightsAttr().Get(Usd.TimeCode(t)) or [], np.float64)
    if len(weights) != len(anim_names):
        raise WarpfaceError(f"{path}: {anim_prim.GetPath()}.blendShapeWeights has {len(weights)} values at time {t:g}, "
                            f"expected {len(anim_names)}")
    if len(names) != len(targets):
        raise WarpfaceError(f"{path}: {prim.GetPath()} names {len(names)} blend shapes but targets {len(targets)}")
    out = rest.copy()
    for name, target in zip(names, targets):
        if name not in anim_names:
            continue
        w = weights[anim_names.index(name)]
        bs = UsdSkel.BlendShape(stage.GetPrimAtPath(target))
        off = np.asarray(bs.GetOffsetsAttr().Get(), np.float64).reshape(-1, 3)
        idx = bs.GetPointIndicesAttr().Get()
        if idx is not None and len(idx):
            out[np.asarray(idx, np.int64)] += w * off
        else:
            if len(off) != len(rest):
                raise WarpfaceError(f"{path}: {target} has {len(off)} offsets for {len(rest)} points")
            out += w * off
    return out.astype(np.float32)


def _png(path: str, image: np.ndarray):
    import cv2
    if not cv2.imwrite(path, image):
        raise WarpfaceError(f"{path}: could not write the image")


def write_synthetic(out: str, syn, *, triangles: np.ndarray, vertices: np.ndarray, meters_per_unit: float,
                    up_axis: str, fps: float, tcps: float, provenance: dict, write_landmarks: bool = False,
                    landmark_vertices: np.ndarray | None = None) -> dict:
    """Write the capture to ``out`` with its images in ``<stem>_images/`` and the truth in ``<stem>.truth.npz``,
    each atomically. Returns the two extra paths.
    """
    stem = os.path.splitext(out)[0]
    img_dir, truth = stem + "_images", stem + ".truth.npz"
    tmp_dir = os.path.join(os.path.dirname(os.path.abspath(out)), f".{os.path.basename(img_dir)}.{os.getpid()}.tmp")
    shutil.rmtree(tmp_dir, ignore_errors=True)
    T = len(syn.times)
    rel = []
    try:
        for v, cams in enumerate(syn.cameras):
            name = cams[0].name
            os.makedirs(os.path.join(tmp_dir, name))
            paths = []
            for t in range(T):
                fn = f"{name}/frame_{t:04d}.png"
                _png(os.path.join(tmp_dir, fn), syn.images[v][t])
                paths.append(os.path.basename(img_dir) + "/" + fn)
            rel.append(paths)
        with AtomicStage(out) as a:
            st = a.stage
            UsdGeom.SetStageMetersPerUnit(st, meters_per_unit)
            UsdGeom.SetStageUpAxis(st, up_axis)
            st.SetFramesPerSecond(fps)
            st.SetTimeCodesPerSecond(tcps)
            st.SetStartTimeCode(float(syn.times[0]))
            st.SetEndTimeCode(float(syn.times[-1]))
            root = UsdGeom.Xform.Define(st, "/Capture")
            st.SetDefaultPrim(root.GetPrim())
            layer = st.GetRootLayer()
            layer.customLayerData = {**layer.customLayerData, **{f"warpface:{k}": str(v) for k, v in provenance.items()}}
            scan = UsdGeom.Points.Define(st, "/Capture/scan")
            for t, P in zip(syn.times, syn.scans):
                tc = Usd.TimeCode(float(t))
                scan.GetPointsAttr().Set(vec3f_array(P, "scan points"), tc)
                scan.GetExtentAttr().Set(UsdGeom.PointBased.ComputeExtent(vec3f_array(P, "scan points")), tc)
            scan.GetWidthsAttr().Set(Vt.FloatArray([0.05]))
            scan.SetWidthsInterpolation(UsdGeom.Tokens.constant)
            for v, cams in enumerate(syn.cameras):
                define_camera(st, f"/Capture/cameras/{cams[0].name}", cams, syn.times, rel[v])
            if write_landmarks and syn.landmarks is not None:
                lm = UsdGeom.Points.Define(st, "/Capture/landmarks")
                for t, K in zip(syn.times, syn.landmarks):
                    lm.GetPointsAttr().Set(vec3f_array(K, "landmarks"), Usd.TimeCode(float(t)))
                lm.GetIdsAttr().Set(Vt.Int64Array([int(i) for i in range(syn.landmarks.shape[1])]))
            if os.path.exists(img_dir):
                shutil.rmtree(img_dir)
            os.replace(tmp_dir, img_dir)
            a.commit()
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    offsets = np.concatenate([[0], np.cumsum([len(f) for f in syn.truth_face])]).astype(np.int64)
    tmp_npz = truth + f".{os.getpid()}.tmp.npz"
    np.savez_compressed(tmp_npz, times=syn.times, vertices=np.asarray(vertices, np.float32),
                        triangles=np.asarray(triangles, np.int32), offsets=offsets,
                        face=np.concatenate(syn.truth_face), bary=np.concatenate(syn.truth_bary),
                        landmarks=syn.landmarks if syn.landmarks is not None else np.zeros((0, 0, 3), np.float32),
                        landmark_vertices=np.zeros(0, np.int64) if landmark_vertices is None
                        else np.asarray(landmark_vertices, np.int64))
    os.replace(tmp_npz, truth)
    return {"images": img_dir, "truth": truth}
