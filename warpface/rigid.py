"""Rigid head motion per frame: robust point-to-plane ICP of the reference scan onto every frame's scan.

The key-point RBFs then model expression in the head's frame, so skin that only rides on the skull
(forehead, temples, nose bridge) follows the whole face's rigid motion instead of an extrapolation of noisy
landmarks. Shapes: T frames; rotations (T, 3, 3), translations (T, 3), x_t = R_t x_0 + t_t, stage units.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from .device import gpu_lanes
from .kernels import rigid as _k
from .nearest import spatial_order

__all__ = ["kabsch", "rotation", "head_motion", "landmark_head_motion"]

SHARED_AFTER = 4        # per-frame iterations before the robust weights are shared over frames
# GPU threads that sum one frame's normal equations (then added in lane order)
SUM_LANES = 64


def kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray | None = None):
    """Least-squares rigid R (3, 3), t (3,) with R a + t ~ b for points a, b (n, 3) and optional weights (n,)."""
    w = np.ones(len(a)) if w is None else w
    ws = max(w.sum(), 1e-30)
    ca, cb = (w[:, None] * a).sum(0) / ws, (w[:, None] * b).sum(0) / ws
    H = ((a - ca) * w[:, None]).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, cb - R @ ca


def landmark_head_motion(keypoints: np.ndarray, valid: np.ndarray, ref: int, *, iterations: int = 10):
    """Rigid motion of each frame's key points (T, K, 3) relative to frame ``ref`` by a robust Kabsch fit: the
    expression is an outlier (Geman-McClure weights on the residuals, rescaled by their median every round), so the
    key points that move least with the face carry the fit. valid (T, K). Returns R (T, 3, 3), t (T, 3) float64;
    frames with fewer than 3 shared key points get the identity.
    """
    T = keypoints.shape[0]
    R = np.tile(np.eye(3), (T, 1, 1))
    t = np.zeros((T, 3))
    for f in range(T):
        ok = valid[f] & valid[ref]
        if f == ref or ok.sum() < 3:
            continue
        a, b = keypoints[ref, ok].astype(np.float64), keypoints[f, ok].astype(np.float64)
        w = np.ones(len(a))
        for _ in range(iterations):
            R[f], t[f] = kabsch(a, b, w)
            r = np.linalg.norm(a @ R[f].T + t[f] - b, axis=1)
            w = 1.0 / (1.0 + (r / (2.0 * np.median(r) + 1e-12)) ** 2) ** 2
    return R, t


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products a x b of vectors (..., 3): the values of np.cross, without its copies and axis moves."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), np.result_type(a, b))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def rotation(w: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) float64 of rotation vectors w (..., 3) (axis times angle, radians), by Rodrigues'
    formula; the identity below 1e-12 rad.
    """
    w = np.asarray(w, np.float64)
    th = np.linalg.norm(w, axis=-1)
    k = w / np.maximum(th, 1e-300)[..., None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    out = np.eye(3) + np.sin(th)[..., None, None] * K + (1 - np.cos(th))[..., None, None] * K @ K
    out[th < 1e-12] = np.eye(3)
    return out


def _sum_lanes(dev: str) -> int:
    """Threads per frame of the normal equations' sums (warpface.device.gpu_lanes)."""
    return gpu_lanes(dev, SUM_LANES)


class _Placement:
    """The samples (n, 3) placed in frames (F,) of a FrameIndex, chunk by chunk on its device: the per-sample
    point-to-plane terms (warpface.kernels.rigid) stay there between ``residuals`` and ``normal_equations``.
    """

    def __init__(self, scan_index, samples: np.ndarray, frames: np.ndarray):
        self.index, self.frames, self.n = scan_index, frames, len(samples)
        dev = scan_index.device
        self.src = wp.array(samples, dtype=wp.vec3d, device=dev)
        self.chunks = []
        for a, b in scan_index.ranges():
            rows = np.flatnonzero((frames >= a) & (frames < b))
            if len(rows) == 0:
                continue
            m = len(rows) * self.n
            self.chunks.append(dict(
                a=a, rows=rows,
                groups=wp.array(np.repeat(frames[rows] - a, self.n).astype(np.int32), dtype=wp.int32, device=dev),
                # the samples in spatial order in every frame's query block (speed only)
                order=wp.array(spatial_order(samples, scan_index.cell, frames=len(rows)), dtype=wp.int32, device=dev),
                z=wp.empty(m, dtype=wp.vec3d, device=dev), query=wp.empty(m, dtype=wp.vec3, device=dev),
                normal=wp.empty(m, dtype=wp.vec3d, device=dev), r=wp.empty(m, dtype=wp.float64, device=dev),
                dist=wp.empty(m, dtype=wp.float64, device=dev)))

    def residuals(self, R: np.ndarray, t: np.ndarray):
        """Place the samples by R (T, 3, 3), t (T, 3) and find each one's nearest scan point in its frame: the
        point-to-plane residuals and the distances (F, n) float64 (0 and inf where a frame has no point).
        """
        dev, n = self.index.device, self.n
        r = np.empty((len(self.frames), n))
        dist = np.empty((len(self.frames), n))
        for c in self.chunks:
            f = self.frames[c["rows"]]
            Rw = wp.array(np.ascontiguousarray(R[f], np.float64), dtype=wp.mat33d, device=dev)
            tw = wp.array(np.ascontiguousarray(t[f], np.float64), dtype=wp.vec3d, device=dev)
            wp.launch(_k.place_samples, dim=(len(f), n), inputs=[self.src, Rw, tw], outputs=[c["z"], c["query"]],
                      device=dev)
            chunk = self.index.index(c["a"])
            _, idx = chunk.nearest(c["query"], c["groups"], order=c["order"])
            wp.launch(_k.plane_residuals, dim=c["z"].shape[0],
                      inputs=[c["z"], idx, chunk.points, self.index.chunk_normals(c["a"])],
                      outputs=[c["r"], c["dist"], c["normal"]], device=dev)
            r[c["rows"]], dist[c["rows"]] = c["r"].numpy().reshape(-1, n), c["dist"].numpy().reshape(-1, n)
        return r, dist

    def normal_equations(self, w: np.ndarray):
        """The Gauss-Newton normal equations of the last ``residuals`` with sample weights w (F, n): A (F, 6, 6)
        and b (F, 6) float64, J^T W J and J^T W r in (omega, tau).
        """
        dev, n = self.index.device, self.n
        out = np.empty((len(self.frames), 42))
        for c in self.chunks:
            rows = c["rows"]
            ww = wp.array(np.ascontiguousarray(w[rows], np.float64).reshape(-1), dtype=wp.float64, device=dev)
            lanes = _sum_lanes(dev)
            o = wp.empty((len(rows), lanes, 42), dtype=wp.float64, device=dev)
            wp.launch(_k.plane_normal_equations, dim=(len(rows), lanes), inputs=[c["z"], c["normal"], c["r"], ww, n],
                      outputs=[o], device=dev)
            out[rows] = o.numpy().sum(1)
        return out[:, :36].reshape(-1, 6, 6), out[:, 36:]


def head_motion(scan_index, ref_points: np.ndarray, ref: int, keypoints: np.ndarray,
                valid: np.ndarray, *, samples: int = 4000, iterations: int = 12, seed: int = 0,
                keypoint_reach: float = 0.0, shared_after: int | None = SHARED_AFTER, jaw_plane=None):
    """Rigid motion of the reference scan onto each frame.

    scan_index: the :class:`warpface.nearest.FrameIndex` of every frame's scan (its normals are used).
    ref_points (N, 3); keypoints (T, K, 3) and valid (T, K) seed each frame with a landmark Kabsch fit.
    keypoint_reach > 0 (stage units): weight each sample by 1 - exp(-(d / reach)^2), d its distance to the nearest
    reference key point, so the fit describes the skin beyond the key points, which follows nothing else; near
    them the RBF takes up any rigid error, and their expression (a raised brow, an open jaw) would bias the fit.
    shared_after: after this many per-frame iterations, each sample's robust weight in every frame is also scaled
    by its mean robust weight over all frames: skin that moves with the expression in some frames (a scalp the
    brows pull, a neck the jaw stretches) is not the skull in any, and in the frames where it moves little it
    would otherwise pull the fit by its small, expression-correlated residuals. None: per-frame weights only.
    jaw_plane: optional (origin (3,), up (3,) unit, fade) in stage units: samples below the plane through origin
    normal to up get no weight and those within fade above it a growing one (the skin below the lower lip rides on
    the jaw; for landmarks without the jaw contour, whose distance weighting would otherwise count the jaw as far
    skin).
    Returns R (T, 3, 3), t (T, 3) float64; the reference frame gets the identity.
    """
    T = keypoints.shape[0]
    rng = np.random.default_rng(seed)
    src = ref_points[rng.choice(len(ref_points), size=min(samples, len(ref_points)), replace=False)].astype(np.float64)
    n = len(src)
    far = np.ones(n)
    if keypoint_reach > 0:
        k0 = keypoints[ref][valid[ref]].astype(np.float64)
        if len(k0):
            d = np.sqrt(((src[:, None, :] - k0[None]) ** 2).sum(-1).min(1))
            far = 1.0 - np.exp(-((d / keypoint_reach) ** 2))
    if jaw_plane is not None:
        origin, up, fade = jaw_plane
        h = (src - np.asarray(origin, np.float64)) @ np.asarray(up, np.float64)
        far = far * np.clip(h / max(float(fade), 1e-12), 0.0, 1.0)
    R = np.tile(np.eye(3), (T, 1, 1))
    t = np.zeros((T, 3))
    for f in range(T):
        ok = valid[f] & valid[ref]
        if f != ref and ok.sum() >= 3:
            R[f], t[f] = kabsch(keypoints[ref, ok].astype(np.float64), keypoints[f, ok].astype(np.float64))
    frames = np.array([f for f in range(T) if f != ref], np.int64)
    if len(frames) == 0:
        return R, t
    place = _Placement(scan_index, src, frames)
    shared = np.ones(n)
    for it in range(iterations):
        r, dist = place.residuals(R, t)                                     # (F, n) each
        # Geman-McClure: expression is an outlier
        robust = 1.0 / (1.0 + (r / (2.0 * (np.median(np.abs(r), axis=1, keepdims=True) + 1e-9))) ** 2) ** 2
        if shared_after is not None and it >= shared_after:
            shared = robust.mean(0)
        # one Gauss-Newton step of every frame at once: (F, 6) increments from (F, 6, 6) normal equations
        gate = dist <= 4.0 * (np.median(dist, axis=1, keepdims=True) + 1e-9)
        A, b = place.normal_equations(far * gate * shared * robust)
        x = np.linalg.solve(A + 1e-9 * np.eye(6), -b[..., None])[..., 0]
        dR = rotation(x[:, :3])
        R[frames] = dR @ R[frames]
        t[frames] = (dR @ t[frames][..., None])[..., 0] + x[:, 3:]
        moved = (np.linalg.norm(x[:, :3], axis=1) > 1e-6) | \
            (np.linalg.norm(x[:, 3:], axis=1) > 1e-6 * (1 + np.abs(t[frames]).max(1)))
        if not moved.any():
            if shared_after is None or it >= shared_after:
                break
            shared_after = it + 1       # converged per frame: go on with the shared weights
    return R, t

