"""Rigid head motion per frame: robust point-to-plane ICP of the reference scan onto every frame's scan.

The key-point RBFs then model expression in the head's frame, so skin that only rides on the skull
(forehead, temples, nose bridge) follows the whole face's rigid motion instead of an extrapolation of noisy
landmarks. Shapes: T frames; rotations (T, 3, 3), translations (T, 3), x_t = R_t x_0 + t_t, stage units.
"""
from __future__ import annotations

import numpy as np

from .nearest import spatial_order

__all__ = ["kabsch", "rotation", "head_motion", "landmark_head_motion"]

SHARED_AFTER = 4        # per-frame iterations before the robust weights are shared over frames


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


def head_motion(scan_index, ref_points: np.ndarray, ref: int, keypoints: np.ndarray,
                valid: np.ndarray, *, samples: int = 4000, iterations: int = 12, seed: int = 0,
                keypoint_reach: float = 0.0, shared_after: int | None = SHARED_AFTER):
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
    normals = scan_index.normals_np()
    R = np.tile(np.eye(3), (T, 1, 1))
    t = np.zeros((T, 3))
    for f in range(T):
        ok = valid[f] & valid[ref]
        if f != ref and ok.sum() >= 3:
            R[f], t[f] = kabsch(keypoints[ref, ok].astype(np.float64), keypoints[f, ok].astype(np.float64))
    frames = np.array([f for f in range(T) if f != ref])
    groups = np.repeat(frames.astype(np.int32), n)
    # the samples in spatial order in every frame's query block (speed only)
    order = spatial_order(src, scan_index.cell, frames=len(frames))
    shared = np.ones(n)
    for it in range(iterations):
        z = np.einsum("fij,nj->fni", R[frames], src) + t[frames][:, None]          # (F, n, 3)
        _, idx = scan_index.nearest(z.reshape(-1, 3), groups, order=order)
        y = scan_index.points_np[idx].reshape(len(frames), n, 3).astype(np.float64)
        nn = normals[idx].reshape(len(frames), n, 3).astype(np.float64)
        r = np.einsum("fni,fni->fn", z - y, nn)
        dist = np.linalg.norm(z - y, axis=2)
        # Geman-McClure: expression is an outlier
        robust = 1.0 / (1.0 + (r / (2.0 * (np.median(np.abs(r), axis=1, keepdims=True) + 1e-9))) ** 2) ** 2
        if shared_after is not None and it >= shared_after:
            shared = robust.mean(0)
        # one Gauss-Newton step of every frame at once: (F, 6) increments from (F, 6, 6) normal equations
        gate = dist <= 4.0 * (np.median(dist, axis=1, keepdims=True) + 1e-9)
        w = far * gate * shared * robust
        J = np.concatenate([_cross(z, nn), nn], 2)                          # (F, n, 6): d r / d (omega, tau)
        Jw = (J * w[..., None]).transpose(0, 2, 1)
        x = np.linalg.solve(Jw @ J + 1e-9 * np.eye(6), -(Jw @ r[..., None]))[..., 0]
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

