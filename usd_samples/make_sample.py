"""Generate usd_samples/face_capture.usdc: a small procedural face capture with known ground truth.

    python usd_samples/make_sample.py [OUT.usdc] [--points 15000] [--frames 10] [--seed 7] [--mesh] [--texture]

The face is an analytic height field (forehead, brows, eye sockets, nose, cheeks, lips, chin) in centimetres.
Each frame is an independent random sample of the moving surface (no correspondence between frames) with
sensor noise and a few stray outliers; 30 key points ride on the surface with 0.5 mm of detector-like noise.
The motion is a smile, a jaw drop and a brow raise, plus a small head turn. With --mesh the scan is a
triangulated grid Mesh (same topology every frame) instead of a point cloud. With --performance it writes the face
as an animated Mesh with its key points as landmark vertices, for the virtual scanner:

    python usd_samples/make_sample.py perf.usdc --performance
    warpface synth perf.usdc scanned.usdc --write-landmarks     # point clouds, 3 cameras, images, truth
    warpface usd scanned.usdc tracked.usdc                      # tracks with the written landmarks
This module is also imported by the tests (``build_capture``, ``write_capture``).
"""
from __future__ import annotations

import argparse
import os

import numpy as np

# key points as (u, v) surface parameters: brows, eyes, nose, mouth, cheeks, jaw contour
KEYPOINT_UV = np.array([
    [-0.55, 0.55], [-0.35, 0.6], [-0.15, 0.55], [0.15, 0.55], [0.35, 0.6], [0.55, 0.55],      # brows
    [-0.5, 0.35], [-0.25, 0.35], [0.25, 0.35], [0.5, 0.35],                                   # eye corners
    [0.0, 0.3], [0.0, 0.1], [-0.12, -0.05], [0.0, -0.08], [0.12, -0.05],                       # nose
    [-0.3, -0.42], [-0.12, -0.35], [0.0, -0.34], [0.12, -0.35], [0.3, -0.42],                  # upper lip
    [-0.12, -0.5], [0.0, -0.52], [0.12, -0.5],                                                 # lower lip
    [-0.55, -0.05], [0.55, -0.05],                                                             # cheeks
    [-0.7, -0.45], [-0.4, -0.75], [0.0, -0.85], [0.4, -0.75], [0.7, -0.45],                    # jaw
], np.float64)


def _g(u, v, cu, cv, su, sv):
    return np.exp(-(((u - cu) / su) ** 2 + ((v - cv) / sv) ** 2))


def surface(u, v, a_smile=0.0, a_jaw=0.0, a_brow=0.0):
    """Points (n, 3) in cm of the face at parameters u, v in [-1, 1] under the given expression weights."""
    z = 5.0 * (1 - 0.45 * u ** 2 - 0.25 * v ** 2)
    z += 2.2 * _g(u, v, 0.0, 0.05, 0.12, 0.3)                              # nose
    z += 0.6 * _g(u, v, 0.0, 0.6, 0.6, 0.12)                               # brow ridge
    z -= 0.7 * (_g(u, v, -0.35, 0.35, 0.15, 0.1) + _g(u, v, 0.35, 0.35, 0.15, 0.1))   # eye sockets
    z += 0.5 * (_g(u, v, 0.0, -0.35, 0.25, 0.06) + _g(u, v, 0.0, -0.5, 0.22, 0.06))   # lips
    z += 0.4 * (_g(u, v, -0.5, -0.1, 0.2, 0.2) + _g(u, v, 0.5, -0.1, 0.2, 0.2))       # cheekbones
    x, y = 7.0 * u, 9.0 * v
    # expressions: displacements in cm
    corner = _g(u, v, -0.3, -0.42, 0.2, 0.15) + _g(u, v, 0.3, -0.42, 0.2, 0.15)
    x = x + a_smile * 0.5 * np.sign(u) * corner
    y = y + a_smile * 0.6 * corner
    z = z + a_smile * 0.3 * (_g(u, v, -0.45, -0.2, 0.2, 0.2) + _g(u, v, 0.45, -0.2, 0.2, 0.2))
    jaw = np.clip((-0.42 - v) / 0.4, 0.0, 1.0) ** 1.5 * np.exp(-(u / 0.8) ** 2)
    y = y - a_jaw * 1.2 * jaw
    z = z - a_jaw * 0.3 * jaw
    y = y + a_brow * 0.5 * _g(u, v, 0.0, 0.6, 0.7, 0.2)
    return np.stack([x, y, z], -1)


def _pose(t):
    yaw, tx = 0.06 * np.sin(2 * np.pi * t), 0.3 * np.sin(2 * np.pi * t)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.array([tx, 0.0, 0.0])


def build_capture(points=15000, frames=10, seed=7, noise_cm=0.01, keypoint_noise_cm=0.05, outliers=0.001):
    """Returns dict: scans (list of (n_t, 3) float32), keypoints (T, K, 3) float32, truth (T, N0, 3) float32 (where
    each reference-frame sample really went), uv0 (N0, 2) and weights (T, 3) of the expression curves, uvs (each
    frame's surface coordinates (n_t, 2), outliers not included: the skin each point samples) and colours (each
    frame's (n_t,) float32 luminance of that skin, skin_luminance).
    """
    rng = np.random.default_rng(seed)
    ts = np.linspace(0.0, 1.0, frames)
    amp = np.sin(np.pi * ts) ** 2
    weights = np.stack([amp, 0.6 * amp, 0.8 * np.sin(np.pi * ts) ** 4], 1)
    scans, kps, truth, uv0, uvs = [], [], [], None, []
    for f, t in enumerate(ts):
        R, tr = _pose(t)
        uv = rng.uniform(-1, 1, (points, 2))
        uv = uv[(uv[:, 0] ** 2 / 0.9 + uv[:, 1] ** 2 / 1.0) < 1.0]
        p = surface(uv[:, 0], uv[:, 1], *weights[f]) @ R.T + tr
        p = p + rng.normal(scale=noise_cm, size=p.shape)
        n_out = int(outliers * len(p))
        if n_out:
            lo, hi = p.min(0), p.max(0)
            p = np.concatenate([p, lo + rng.random((n_out, 3)) * (hi - lo)])
        if f == 0:
            uv0 = uv
        uvs.append(uv)
        scans.append(p.astype(np.float32))
        k = surface(KEYPOINT_UV[:, 0], KEYPOINT_UV[:, 1], *weights[f]) @ R.T + tr
        kps.append((k + rng.normal(scale=keypoint_noise_cm, size=k.shape)).astype(np.float32))
    for f, t in enumerate(ts):
        R, tr = _pose(t)
        truth.append((surface(uv0[:, 0], uv0[:, 1], *weights[f]) @ R.T + tr).astype(np.float32))
    # a skin pattern fixed to the surface, as a textured capture's per-point colour (outliers: random)
    crng = np.random.default_rng(seed + 1000)
    colours = [np.concatenate([skin_luminance(uv), crng.random(len(s) - len(uv))]).astype(np.float32)
               for uv, s in zip(uvs, scans)]
    return dict(scans=scans, keypoints=np.stack(kps), truth=np.stack(truth), uv0=uv0, weights=weights, uvs=uvs,
                colours=colours)


def skin_luminance(uv):
    """A skin-like luminance pattern (n,) at surface coordinates uv (n, 2): three waves 1.3-2.7 mm long, +-18 %."""
    return 0.5 + 0.06 * (np.cos(23 * uv[:, 0] + 5 * uv[:, 1]) + np.cos(31 * uv[:, 1] - 9 * uv[:, 0] + 1)
                         + np.cos(47 * (uv[:, 0] + uv[:, 1])))


def grid_mesh(n=60):
    """A triangulated (u, v) grid clipped to the face oval: uv (V, 2), counts (F,), indices (3F,)."""
    g = np.linspace(-1, 1, n)
    U, V = np.meshgrid(g, g)
    uv = np.stack([U.ravel(), V.ravel()], 1)
    inside = (uv[:, 0] ** 2 / 0.9 + uv[:, 1] ** 2) < 1.0
    remap = -np.ones(len(uv), np.int64)
    remap[inside] = np.arange(inside.sum())
    quads = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j
            if inside[[a, b, c, d]].all():
                quads += [[remap[a], remap[b], remap[c]], [remap[a], remap[c], remap[d]]]
    tris = np.array(quads, np.int32)
    return uv[inside], np.full(len(tris), 3, np.int32), tris.ravel()


def write_capture(path, cap=None, *, mesh=False, fps=24.0, meters_per_unit=0.01, frames=10, points=15000, seed=7,
                  texture=False):
    """Write a capture in the warpface input contract: /Capture/scan and /Capture/landmarks; with texture, the
    points' colours as the scan's primvars:displayColor (a textured capture).
    """
    from pxr import Sdf, Usd, UsdGeom, Vt
    cap = cap or build_capture(points=points, frames=frames, seed=seed)
    T = len(cap["scans"])
    stage = Usd.Stage.CreateNew(path)
    if meters_per_unit is not None:
        UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(T - 1)
    root = UsdGeom.Xform.Define(stage, "/Capture")
    stage.SetDefaultPrim(root.GetPrim())
    if mesh:
        uv, counts, idx = grid_mesh()
        scan = UsdGeom.Mesh.Define(stage, "/Capture/scan")
        scan.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts))
        scan.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(idx.astype(np.int32)))
        scan.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        ts = np.linspace(0, 1, T)
        frames_pts = [(surface(uv[:, 0], uv[:, 1], *cap["weights"][f]) @ _pose(ts[f])[0].T + _pose(ts[f])[1]).astype(np.float32)
                      for f in range(T)]
    else:
        scan = UsdGeom.Points.Define(stage, "/Capture/scan")
        scan.CreateWidthsAttr(Vt.FloatArray([0.05]))
        scan.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        frames_pts = cap["scans"]
    colour = None
    if texture and not mesh:
        colour = UsdGeom.PrimvarsAPI(scan.GetPrim()).CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray,
                                                                   UsdGeom.Tokens.vertex)
    lm = UsdGeom.Points.Define(stage, "/Capture/landmarks")
    lm.CreateIdsAttr(Vt.Int64Array.FromNumpy(np.arange(cap["keypoints"].shape[1], dtype=np.int64)))
    for t in range(T):
        p = np.ascontiguousarray(frames_pts[t], np.float32)
        assert p.ndim == 2 and p.shape[1] == 3
        arr = Vt.Vec3fArray.FromNumpy(p)
        scan.GetPointsAttr().Set(arr, t)
        scan.GetExtentAttr().Set(UsdGeom.PointBased.ComputeExtent(arr), t)
        if colour is not None:
            grey = np.repeat(np.clip(cap["colours"][t], 0.0, 1.0)[:, None], 3, axis=1).astype(np.float32)
            colour.Set(Vt.Vec3fArray.FromNumpy(grey), t)
        k = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(cap["keypoints"][t], np.float32))
        lm.GetPointsAttr().Set(k, t)
        lm.GetExtentAttr().Set(UsdGeom.PointBased.ComputeExtent(k), t)
    stage.GetRootLayer().Save()
    return cap


def write_performance(path, *, frames=10, n=80):
    """The procedural face as an animated Mesh (time-sampled points) with warpface:landmarkVertices: the input of
    `warpface synth`, which turns it into a capture with cameras and images.
    """
    from pxr import Sdf, Usd, UsdGeom, Vt
    uv, counts, idx = grid_mesh(n)
    # the key points become vertices of the grid: append them, so the mesh carries its own landmarks
    uv = np.concatenate([uv, KEYPOINT_UV])
    ts = np.linspace(0.0, 1.0, frames)
    amp = np.sin(np.pi * ts) ** 2
    weights = np.stack([amp, 0.6 * amp, 0.8 * np.sin(np.pi * ts) ** 4], 1)
    stage = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(frames - 1)
    root = UsdGeom.Xform.Define(stage, "/Performance")
    stage.SetDefaultPrim(root.GetPrim())
    m = UsdGeom.Mesh.Define(stage, "/Performance/face")
    m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(idx.astype(np.int32)))
    m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    m.GetPrim().CreateAttribute("warpface:landmarkVertices", Sdf.ValueTypeNames.IntArray, custom=True).Set(
        Vt.IntArray.FromNumpy(np.arange(len(uv) - len(KEYPOINT_UV), len(uv), dtype=np.int32)))
    for f, t in enumerate(ts):
        R, tr = _pose(t)
        p = (surface(uv[:, 0], uv[:, 1], *weights[f]) @ R.T + tr).astype(np.float32)
        m.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(p), f)
    stage.GetRootLayer().Save()


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", nargs="?", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "face_capture.usdc"))
    ap.add_argument("--points", type=int, default=15000)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--mesh", action="store_true")
    ap.add_argument("--texture", action="store_true", help="give the scan's points a skin pattern as their colours "
                    "(primvars:displayColor), which the tracker uses to hold the skin where its pattern matches")
    ap.add_argument("--performance", action="store_true", help="write the animated face Mesh instead (the input of "
                    "`warpface synth OUT capture.usdc --write-landmarks`, which scans it with cameras and images)")
    a = ap.parse_args()
    tmp = a.out + ".tmp.usdc"
    if a.performance:
        write_performance(tmp, frames=a.frames)
    else:
        write_capture(tmp, mesh=a.mesh, frames=a.frames, points=a.points, seed=a.seed, texture=a.texture)
    os.replace(tmp, a.out)
    print(f"wrote {a.out} ({os.path.getsize(a.out) / 1e6:.1f} MB)")
