"""Capture cameras in USD: UsdGeomCamera prims with OpenCV intrinsics, translate + orient extrinsics and a
time-sampled ``warpface:image`` path per frame (see docs/usd-contract.md, "Cameras and images").
"""
from __future__ import annotations

import os

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from ..cameras import Camera, K_from_usd_lens, View, usd_lens_from_K
from ..errors import WarpfaceError

__all__ = ["find_views", "define_camera"]

IMAGE_ATTR = "warpface:image"
K_ATTR = "warpface:intrinsics:K"
SIZE_ATTR = "warpface:intrinsics:imageSize"
DIST_ATTR = "warpface:intrinsics:distortion"


def _image_paths(prim, times) -> list:
    attr = prim.GetAttribute(IMAGE_ATTR)
    # strings hold their value between samples: a frame without its own sample has no image
    samples = np.array(attr.GetTimeSamples(), np.float64) if attr else np.zeros(0)
    out = []
    for t in times:
        if len(samples) and not np.any(np.abs(samples - t) < 1e-6):
            out.append(None)
            continue
        v = attr.Get(Usd.TimeCode(t)) if attr else None
        if not v:
            out.append(None)
            continue
        v = str(v)
        if not os.path.isabs(v):
            # relative to the layer that authored the value, as asset paths are
            stack = attr.GetPropertyStack(Usd.TimeCode(t))
            layer = stack[0].layer if stack else prim.GetStage().GetRootLayer()
            v = os.path.normpath(os.path.join(os.path.dirname(layer.realPath or layer.identifier), v))
        out.append(v)
    return out


def _intrinsics(prim, path, images) -> tuple[np.ndarray, tuple, np.ndarray]:
    where = f"{path}: camera {prim.GetPath()}"
    size_attr = prim.GetAttribute(SIZE_ATTR)
    size = tuple(int(v) for v in size_attr.Get()) if size_attr and size_attr.HasAuthoredValue() else None
    if size is None:
        # the image itself says how big it is
        import cv2
        for im in images:
            if im and os.path.isfile(im):
                a = cv2.imread(im, cv2.IMREAD_GRAYSCALE)
                if a is not None:
                    size = (a.shape[1], a.shape[0])
                    break
    if size is None or len(size) != 2 or min(size) <= 0:
        raise WarpfaceError(f"{where} has no image size: author {SIZE_ATTR} (int2) or give readable images")
    k_attr = prim.GetAttribute(K_ATTR)
    if k_attr and k_attr.HasAuthoredValue():
        K = np.asarray(k_attr.Get(), np.float64).reshape(-1)
        if K.size != 9:
            raise WarpfaceError(f"{where}: {K_ATTR} has {K.size} values, expected a 3x3 matrix")
        K = K.reshape(3, 3)
    else:
        cam = UsdGeom.Camera(prim)
        if not cam.GetFocalLengthAttr().HasAuthoredValue() or not cam.GetHorizontalApertureAttr().HasAuthoredValue():
            raise WarpfaceError(f"{where} has no intrinsics: expected {K_ATTR} or authored focalLength and "
                                f"horizontalAperture")
        lens = {"focalLength": cam.GetFocalLengthAttr().Get(), "horizontalAperture": cam.GetHorizontalApertureAttr().Get(),
                "verticalAperture": cam.GetVerticalApertureAttr().Get(),
                "horizontalApertureOffset": cam.GetHorizontalApertureOffsetAttr().Get() or 0.0,
                "verticalApertureOffset": cam.GetVerticalApertureOffsetAttr().Get() or 0.0}
        K = K_from_usd_lens({k: float(v) for k, v in lens.items()}, size)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise WarpfaceError(f"{where}: intrinsics are not a valid camera matrix (fx, fy must be positive)")
    d_attr = prim.GetAttribute(DIST_ATTR)
    dist = np.asarray(d_attr.Get(), np.float64) if d_attr and d_attr.HasAuthoredValue() else np.zeros(0)
    return K, size, dist


def find_views(stage, path: str, root: str, times) -> list[View]:
    """Every camera under ``root`` that carries ``warpface:image``, read at ``times``. Raises WarpfaceError for a
    camera without intrinsics.
    """
    rprim = stage.GetPrimAtPath(root) if root else stage.GetPseudoRoot()
    if not rprim:
        return []
    views = []
    cache = UsdGeom.XformCache()
    for prim in Usd.PrimRange(rprim):
        if not prim.IsA(UsdGeom.Camera) or not prim.GetAttribute(IMAGE_ATTR):
            continue
        images = _image_paths(prim, times)
        K, size, dist = _intrinsics(prim, path, images)
        xf = UsdGeom.Xformable(prim)
        cams = []
        for t in times:
            cache.SetTime(Usd.TimeCode(t))
            M = np.array(cache.GetLocalToWorldTransform(prim), np.float64)   # row-vector convention
            rot, trans = M[:3, :3].T, M[3, :3]
            scale = np.linalg.norm(rot, axis=0)
            cams.append(Camera.from_usd_transform(rot / scale, trans, K=K, image_size=size, distortion=dist,
                                                  name=prim.GetName()))
        del xf
        views.append(View(name=prim.GetName(), prim=str(prim.GetPath()), cameras=cams, images=images))
    return views


def define_camera(stage, prim_path: str, cameras: list[Camera], times, images: list | None = None) -> None:
    """Author one UsdGeomCamera: intrinsics from cameras[0] (lens attributes and the exact OpenCV values),
    translate + orient ops (time-sampled when the camera moves) and ``warpface:image`` strings per time.
    """
    c0 = cameras[0]
    if any(not np.allclose(c.K, c0.K) or c.image_size != c0.image_size for c in cameras):
        raise ValueError(f"{prim_path}: intrinsics must be the same in every frame (only the pose may move)")
    cam = UsdGeom.Camera.Define(stage, prim_path)
    for k, v in usd_lens_from_K(c0.K, c0.image_size).items():
        cam.GetPrim().GetAttribute(k).Set(float(v))
    cam.GetClippingRangeAttr().Set(Gf.Vec2f(0.1, 1.0e5))
    p = cam.GetPrim()
    p.CreateAttribute(K_ATTR, Sdf.ValueTypeNames.Matrix3d, custom=True).Set(Gf.Matrix3d(*c0.K.ravel().tolist()))
    p.CreateAttribute(SIZE_ATTR, Sdf.ValueTypeNames.Int2, custom=True).Set(Gf.Vec2i(*c0.image_size))
    p.CreateAttribute(DIST_ATTR, Sdf.ValueTypeNames.DoubleArray, custom=True).Set(
        Vt.DoubleArray([float(x) for x in c0.distortion]))
    moving = any(not (np.allclose(c.R, c0.R) and np.allclose(c.t, c0.t)) for c in cameras)
    top = cam.AddTranslateOp()
    oop = cam.AddOrientOp()
    for i, c in enumerate(cameras if moving else cameras[:1]):
        rot, trans = c.usd_transform()
        q = Gf.Matrix3d(*rot.T.ravel().tolist()).ExtractRotation().GetQuat()   # Gf is row-vector: pass R^T
        qf = Gf.Quatf(float(q.GetReal()), Gf.Vec3f(*q.GetImaginary()))
        if moving:
            top.Set(Gf.Vec3d(*trans.tolist()), Usd.TimeCode(times[i]))
            oop.Set(qf, Usd.TimeCode(times[i]))
        else:
            top.Set(Gf.Vec3d(*trans.tolist()))
            oop.Set(qf)
    attr = p.CreateAttribute(IMAGE_ATTR, Sdf.ValueTypeNames.String, custom=True)
    for t, im in zip(times, images or []):
        if im is not None:
            attr.Set(str(im), Usd.TimeCode(t))
