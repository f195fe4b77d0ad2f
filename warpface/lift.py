"""Lift 2-D landmarks (pixels in one or more calibrated views) onto a frame's scan: 3-D key points with confidence.

Naive ray casting fails where a ray grazes a silhouette or passes between parted lips (it hits the far side of
the face, centimetres off). Here each ray takes the *front* surface among the scan points that project within
``radius_px`` of the landmark; when none does, it snaps to the nearest visible surface within ``search_px`` and
its confidence drops with that gap. With several views the rays are triangulated, views that disagree are dropped,
and the result is put back on the surface through the most confident view.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .cameras import Camera
from .kernels import lift as _k
from .kernels import raycast as _rk
from .settings import LiftSettings

__all__ = ["ViewLift", "lift_view", "lift_landmarks"]

@dataclass
class ViewLift:
    """One view's lift of L landmarks. points (L, 3) float64 (NaN where missing); confidence (L,) in [0, 1];
    on_ray (L,) bool: the surface was found on the ray itself (not snapped from nearby).
    """

    points: np.ndarray
    confidence: np.ndarray
    on_ray: np.ndarray


class _ProjectedScan:
    """A scan projected into one camera, with a hash grid over the image positions."""

    def __init__(self, scan: wp.array, camera: Camera, cell: float, device: str):
        n = scan.shape[0]
        pix = wp.empty(n, dtype=wp.vec2, device=device)
        self.depth = wp.empty(n, dtype=wp.float32, device=device)
        wp.launch(_rk.project_points, dim=n, inputs=[scan, wp.mat33(*camera.R.ravel()), wp.vec3(*camera.t),
                                                     wp.mat33(*camera.K.ravel())], outputs=[pix, self.depth], device=device)
        p2 = pix.numpy()
        p3 = np.zeros((n, 3), np.float32)
        p3[:, :2] = p2
        self.pixel3 = wp.array(p3, dtype=wp.vec3, device=device)
        self.grid = wp.HashGrid(128, 128, 1, device=device)
        self.grid.build(self.pixel3, float(cell))


def lift_view(scan: np.ndarray | wp.array, camera: Camera, pixels: np.ndarray, *, mm_per_unit: float, device: str,
              settings: LiftSettings | None = None, confidence: np.ndarray | None = None,
              _projected: _ProjectedScan | None = None) -> ViewLift:
    """Lift landmark pixels (L, 2) of one view (NaN rows: not detected) onto a scan (n, 3), stage units.

    confidence (L,): the detector's, multiplied into the result's (default 1).
    """
    s = settings or LiftSettings()
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    L = len(pixels)
    conf_in = np.ones(L) if confidence is None else np.asarray(confidence, np.float64)
    pts = scan if isinstance(scan, wp.array) else wp.array(np.ascontiguousarray(scan, np.float32), dtype=wp.vec3, device=device)
    proj = _projected or _ProjectedScan(pts, camera, s.search_px, device)
    ok = np.isfinite(pixels).all(1)
    # detections are in the distorted image; the projection above is ideal pinhole
    ideal = np.full_like(pixels, -1e6)
    if ok.any():
        ideal[ok] = camera.undistort_pixels(pixels[ok])
    tgt = wp.array(ideal.astype(np.float32), dtype=wp.vec2, device=device)
    z = wp.empty(L, dtype=wp.float32, device=device)
    p = wp.empty(L, dtype=wp.vec3, device=device)
    gap = wp.empty(L, dtype=wp.float32, device=device)
    behind = wp.empty(L, dtype=wp.float32, device=device)
    wp.launch(_k.lift_pixels, dim=L, inputs=[proj.grid.id, proj.pixel3, proj.depth, pts, tgt, float(s.radius_px),
                                             float(s.search_px), float(s.edge_px), float(s.tolerance_mm / mm_per_unit),
                                             float(s.jump_mm / mm_per_unit)],
              outputs=[z, p, gap, behind], device=device)
    z, p, gap, behind = z.numpy().astype(np.float64), p.numpy().astype(np.float64), gap.numpy(), behind.numpy()
    found = ok & (z > 0)
    on_ray = found & (gap <= s.radius_px)
    out = np.full((L, 3), np.nan)
    if on_ray.any():
        C, d = camera.rays(pixels[on_ray])
        dz = d @ camera.R[2]          # the optical-axis component of each unit ray
        out[on_ray] = C + d * (z[on_ray] / dz)[:, None]
    snapped = found & ~on_ray
    out[snapped] = p[snapped]
    miss = np.clip((gap - s.radius_px) / s.radius_px, 0.0, None)
    conf = conf_in * np.exp(-0.5 * miss ** 2) * (1.0 - 0.5 * behind)
    conf = np.where(found, conf, 0.0)
    return ViewLift(points=out, confidence=conf, on_ray=on_ray)


def lift_landmarks(scan: np.ndarray, cameras: list[Camera], pixels: np.ndarray, *, mm_per_unit: float, device: str,
                   settings: LiftSettings | None = None, confidence: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Lift one frame's landmarks seen in V views.

    scan (n, 3) stage units; pixels (V, L, 2), NaN where a view did not detect a landmark; confidence (V, L) or None.
    Returns (points (L, 3) float64, NaN where no view found the surface; confidence (L,) in [0, 1]).
    """
    s = settings or LiftSettings()
    pixels = np.asarray(pixels, np.float64)
    V, L = pixels.shape[:2]
    if len(cameras) != V:
        raise ValueError(f"lift_landmarks: {len(cameras)} cameras for {V} views of pixels")
    pts = wp.array(np.ascontiguousarray(scan, np.float32), dtype=wp.vec3, device=device)
    projected = [_ProjectedScan(pts, cam, s.search_px, device) for cam in cameras]
    lifts = [lift_view(pts, cam, pixels[v], mm_per_unit=mm_per_unit, device=device, settings=s,
                       confidence=None if confidence is None else confidence[v], _projected=projected[v])
             for v, cam in enumerate(cameras)]
    P = np.stack([lf.points for lf in lifts])            # (V, L, 3)
    W = np.stack([lf.confidence for lf in lifts])        # (V, L)
    W = np.where(W >= s.min_confidence, W, 0.0)
    out = np.full((L, 3), np.nan)
    conf = np.zeros(L)
    tol = s.max_disagreement_mm / mm_per_unit
    best = np.argmax(W, axis=0)
    for l in range(L):
        use = W[:, l] > 0
        if not use.any():
            continue
        b = best[l]
        if s.combine == "best" or use.sum() == 1:
            out[l], conf[l] = P[b, l], W[b, l]
            continue
        # the views must agree about where the landmark is; start from the best one and keep those within tol
        agree = use & (np.linalg.norm(P[:, l] - P[b, l], axis=1) <= 2.0 * tol)
        if s.combine == "mean" or agree.sum() == 1:
            w = W[agree, l]
            out[l] = (w[:, None] * P[agree, l]).sum(0) / w.sum()
            conf[l] = float(w.max())
            continue
        X = _intersect_rays([cameras[v] for v in np.flatnonzero(agree)], pixels[agree, l], W[agree, l])
        if X is None or np.linalg.norm(X - P[b, l]) > tol:
            out[l], conf[l] = P[b, l], W[b, l]
            continue
        # back onto the surface, through the most confident view
        uv, _ = cameras[b].project(X[None])
        on = lift_view(pts, cameras[b], uv, mm_per_unit=mm_per_unit, device=device, settings=s,
                       _projected=projected[b])
        # the surface point must stay near the rays: through a hole in the scan (an unscanned eye) the
        # reprojection can land on the far side of the head
        if np.isfinite(on.points[0]).all() and np.linalg.norm(on.points[0] - X) <= tol:
            out[l] = on.points[0]
        else:
            out[l] = P[b, l]
        conf[l] = float(W[agree, l].max())
    return out, conf


def _intersect_rays(cameras: list[Camera], pixels: np.ndarray, weights: np.ndarray) -> np.ndarray | None:
    """The point (3,) nearest, in weighted least squares, to every view's ray; None when the rays are parallel."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for cam, uv, w in zip(cameras, pixels, weights):
        C, d = cam.rays(uv[None])
        Pp = np.eye(3) - np.outer(d[0], d[0])
        A += w * Pp
        b += w * Pp @ C
    if np.linalg.cond(A) > 1e6:
        return None
    return np.linalg.solve(A, b)
