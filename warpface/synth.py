"""A virtual multi-view face scanner: an animated mesh in, a capture out, as a structured-light or photogrammetry
rig would make it, with the ground truth kept.

Per frame: the visible surface only (rays from every camera, Warp ``wp.Mesh`` ray casting), subsampled to a point
budget, with depth noise along the rays and stray outliers; a shaded grey image from each camera; and for every scan
point the triangle and barycentric coordinates it came from (outliers: -1).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cameras import Camera, camera_rig
from .progress import Reporter
from .render import MeshCaster, shade
from .settings import ScannerSettings

__all__ = ["SyntheticCapture", "synthesize", "barycentric_points"]


@dataclass
class SyntheticCapture:
    """scans: T arrays (n_t, 3) float32; truth_face: T arrays (n_t,) int32 triangle of each point (-1: outlier);
    truth_bary: T arrays (n_t, 2) float32 in Warp's convention (p = u*a + v*b + (1-u-v)*c);
    images: V lists of T (H, W) uint8; cameras: V lists of T Camera; landmarks: (T, L, 3) float32 or None.
    """

    times: np.ndarray
    scans: list
    truth_face: list
    truth_bary: list
    images: list
    cameras: list
    landmarks: np.ndarray | None


def barycentric_points(vertices: np.ndarray, triangles: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Surface points (n, 3) from triangle ids (n,) and barycentrics (n, 2) in Warp's convention; NaN for face -1."""
    ok = face >= 0
    out = np.full((len(face), 3), np.nan, np.float64)
    tri = triangles[face[ok]]
    u, v = bary[ok, 0:1].astype(np.float64), bary[ok, 1:2].astype(np.float64)
    out[ok] = u * vertices[tri[:, 0]] + v * vertices[tri[:, 1]] + (1.0 - u - v) * vertices[tri[:, 2]]
    return out


def synthesize(vertices: np.ndarray, triangles: np.ndarray, times: np.ndarray | None = None, *,
               settings: ScannerSettings | None = None, mm_per_unit: float = 10.0, device: str = "cpu",
               scan_triangles: np.ndarray | None = None, landmark_vertices: np.ndarray | None = None,
               cameras: list[Camera] | None = None, quiet: bool = True) -> SyntheticCapture:
    """Scan an animated mesh.

    vertices (T, V, 3) stage units; triangles (F, 3); scan_triangles: (F,) bool, the triangles that return points
    (others, e.g. eyeballs, only occlude and appear in images); landmark_vertices (L,) int: vertices whose true
    positions are returned as ``landmarks``; cameras: a fixed rig (default: ``camera_rig`` around frame 0).
    """
    s = settings or ScannerSettings()
    vertices = np.asarray(vertices, np.float32)
    if vertices.ndim != 3 or vertices.shape[2] != 3:
        raise ValueError(f"synthesize: vertices must be (T, V, 3), got {vertices.shape}")
    triangles = np.asarray(triangles, np.int64).reshape(-1, 3)
    T = len(vertices)
    times = np.arange(T, dtype=np.float64) if times is None else np.asarray(times, np.float64)
    rng = np.random.default_rng(s.seed)
    mmu = float(mm_per_unit)
    if cameras is None:
        pick = triangles[scan_triangles] if scan_triangles is not None else triangles
        used = vertices[0][np.unique(pick)]
        centre = 0.5 * (used.min(0) + used.max(0))
        radius = 0.5 * float(np.linalg.norm(np.ptp(used, axis=0)[:2]))
        half = s.spread_deg
        yaws = np.linspace(-half, half, s.cameras) if s.cameras > 1 else np.zeros(1)
        cameras = camera_rig(centre, radius, s.distance_mm / mmu, yaws_deg=tuple(yaws), image_size=s.image_size,
                             up=s.up, forward=s.forward, fill=0.95)
    caster = MeshCaster(vertices[0], triangles, device=device)
    scans, faces, barys = [], [], []
    images = [[None] * T for _ in cameras]
    report = Reporter(quiet)
    with report.bar(T, "scanning") as bar:
        for t in range(T):
            if t:
                caster.update(vertices[t])
            pts, fid, bar_uv = [], [], []
            for v, cam in enumerate(cameras):
                h = caster.cast(cam)
                images[v][t] = shade(h)
                ok = h.hit if scan_triangles is None else h.hit & scan_triangles[np.maximum(h.face, 0)]
                noise = rng.normal(0.0, s.noise_mm / mmu, int(ok.sum()))[:, None]
                pts.append(h.position[ok] + noise * h.direction[ok])
                fid.append(h.face[ok])
                bar_uv.append(h.bary[ok])
            P, F, B = np.concatenate(pts), np.concatenate(fid), np.concatenate(bar_uv)
            if len(P) > s.points:
                keep = np.sort(rng.choice(len(P), s.points, replace=False))
                P, F, B = P[keep], F[keep], B[keep]
            n_out = int(round(s.outliers * len(P)))
            if n_out:
                lo, hi = P.min(0), P.max(0)
                pad = 0.1 * (hi - lo)
                P = np.concatenate([P, rng.uniform(lo - pad, hi + pad, (n_out, 3))])
                F = np.concatenate([F, np.full(n_out, -1)])
                B = np.concatenate([B, np.zeros((n_out, 2))])
            order = rng.permutation(len(P))    # a scan has no meaningful point order
            scans.append(P[order].astype(np.float32))
            faces.append(F[order].astype(np.int32))
            barys.append(B[order].astype(np.float32))
            bar.update(1)
    lms = None
    if landmark_vertices is not None:
        lms = vertices[:, np.asarray(landmark_vertices, np.int64)].astype(np.float32)
    return SyntheticCapture(times=times, scans=scans, truth_face=faces, truth_bary=barys, images=images,
                            cameras=[[c] * T for c in cameras], landmarks=lms)
