"""Batched local rigid GMM L2 registration (Jian & Vemuri 2011) of small patch pairs, on Warp.

Each patch pair (source x_i, i < m; target y_j, j < n) is registered by maximising the Gauss-transform
cross term of the L2 distance between the two mixtures, over a coarse-to-fine schedule of sigma. Every step
is a majorise-minimise update: the kernel gathers the Gauss-weighted moments of all pairs on the fly, and the
host solves the weighted Procrustes problem (3x3 SVDs, batched in numpy) that increases the objective.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .device import run_split
from .kernels import gmm as _k

__all__ = ["PatchPairs", "make_patch_pairs", "patch_pairs_from_arrays", "register_rigid", "rigid_cost_and_gradient"]


@dataclass
class PatchPairs:
    """P patch pairs on one device. src (S,) vec3 with src_patch (S,) int32; tgt (U,) vec3 with tgt_start (P + 1,)."""

    src: wp.array
    src_patch: wp.array
    tgt: wp.array
    tgt_start: wp.array
    m: np.ndarray
    n: np.ndarray
    src_sum: np.ndarray | None = None
    src_outer: np.ndarray | None = None
    tgt_patch: wp.array | None = None
    src_start: wp.array | None = None       # (P + 1,) int32 patch ranges of src
    _grids: dict | None = None

    def grid(self, cell: float) -> wp.HashGrid:
        """A HashGrid over the targets, grouped by patch, with cells of ``cell`` (made once per cell size)."""
        if self._grids is None:
            self._grids = {}
        if cell not in self._grids:
            g = wp.HashGrid(64, 64, 64, device=self.tgt.device)
            g.build(self.tgt, cell, groups=self.tgt_patch)
            self._grids[cell] = g
        return self._grids[cell]

    @property
    def count(self) -> int:
        """The number of patch pairs."""
        return len(self.m)


def make_patch_pairs(sources: list, targets: list, *, device: str) -> PatchPairs:
    """PatchPairs from lists of (m_p, 3) and (n_p, 3) arrays (already normalised to a common frame)."""
    m = np.array([len(s) for s in sources], np.int64)
    n = np.array([len(t) for t in targets], np.int64)
    src = np.concatenate([np.asarray(s, np.float32).reshape(-1, 3) for s in sources])
    tgt = np.concatenate([np.asarray(t, np.float32).reshape(-1, 3) for t in targets])
    return _patch_pairs(src, m, tgt, n, device)


def patch_pairs_from_arrays(src: np.ndarray, m: np.ndarray, tgt: np.ndarray, n: np.ndarray, ok: np.ndarray, *,
                            device: str) -> PatchPairs:
    """PatchPairs from concatenated patches: src (sum m, 3) with m (P,) points a patch, tgt (sum n, 3) with n (P,).
    A patch not ``ok`` (P,) gets one source point at the origin and one target far from it: it finds no overlap.
    """
    src = np.asarray(src, np.float32).reshape(-1, 3)
    tgt = np.asarray(tgt, np.float32).reshape(-1, 3)
    m, n, bad = np.asarray(m, np.int64), np.asarray(n, np.int64), ~np.asarray(ok, bool)
    if bad.any():
        src, m = _one_row(src, m, bad, 0.0)
        tgt, n = _one_row(tgt, n, bad, 1e3)
    return _patch_pairs(src, m, tgt, n, device)


def _one_row(a: np.ndarray, counts: np.ndarray, bad: np.ndarray, fill: float):
    """Rows a (sum counts, 3) in segments of counts (P,), each ``bad`` segment replaced by one row of ``fill``."""
    seg = np.repeat(np.arange(len(counts)), counts)
    new = np.where(bad, 1, counts)
    start = np.concatenate([[0], np.cumsum(new)[:-1]])
    within = np.arange(len(a)) - np.repeat(np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    out = np.empty((int(new.sum()), 3), a.dtype)
    keep = ~bad[seg]
    out[(start[seg] + within)[keep]] = a[keep]
    out[start[bad]] = fill
    return out, new


def _patch_pairs(src: np.ndarray, m: np.ndarray, tgt: np.ndarray, n: np.ndarray, device: str) -> PatchPairs:
    P = len(m)
    sp = np.repeat(np.arange(P, dtype=np.int32), m)
    ts = np.concatenate([[0], np.cumsum(n)]).astype(np.int32)
    s64 = src.astype(np.float64)
    # per-patch sums in row order (bincount adds sequentially, as a loop would)
    src_sum = np.stack([np.bincount(sp, s64[:, i], minlength=P) for i in range(3)], 1)
    src_outer = np.stack([np.bincount(sp, s64[:, i] * s64[:, j], minlength=P) for i in range(3) for j in range(3)],
                         1).reshape(P, 3, 3)
    tp = np.repeat(np.arange(len(n), dtype=np.int32), n)
    return PatchPairs(wp.array(src, dtype=wp.vec3, device=device), wp.array(sp, dtype=wp.int32, device=device),
                      wp.array(tgt, dtype=wp.vec3, device=device), wp.array(ts, dtype=wp.int32, device=device), m, n,
                      src_sum, src_outer, wp.array(tp, dtype=wp.int32, device=device),
                      wp.array(np.concatenate([[0], np.cumsum(m)]).astype(np.int32), dtype=wp.int32, device=device))


def _moments(n: int, dev: str) -> _k.Moments:
    """Moments (n,) for W, sx, sy, sxy and the inlier count: per source point (rows) or per patch."""
    m = _k.Moments()
    m.w, m.sx, m.sy = wp.empty(n, dtype=float, device=dev), wp.empty(n, dtype=wp.vec3, device=dev), \
        wp.empty(n, dtype=wp.vec3, device=dev)
    m.sxy, m.inliers = wp.empty(n, dtype=wp.mat33, device=dev), wp.empty(n, dtype=float, device=dev)
    return m


def _stats(pp: PatchPairs, R: np.ndarray, t: np.ndarray, sigma: np.ndarray, reach: float | None = None):
    """Per-patch moments W, sx, sy, sxy, inliers under transforms R (..., P, 3, 3), t (..., P, 3): arrays
    (..., P), (..., P, 3), (..., P, 3), (..., P, 3, 3), (..., P), float64. Leading dimensions are transform sets
    evaluated in one launch. sigma (P,); reach: sum only pairs within reach * 2 sigma (None: all).
    """
    dev = str(pp.src.device)
    P = pp.count
    lead = np.shape(t)[:-2]
    K = int(np.prod(lead, dtype=np.int64))
    Rw = wp.array(np.ascontiguousarray(R, np.float32).reshape(K * P, 3, 3), dtype=wp.mat33, device=dev)
    tw = wp.array(np.ascontiguousarray(t, np.float32).reshape(K * P, 3), dtype=wp.vec3, device=dev)
    sw = wp.array(np.asarray(sigma, np.float32), dtype=float, device=dev)
    parts = {}
    grid = None
    if reach is not None and pp.tgt_patch is not None:
        grid = pp.grid(float(reach * 2.0 * np.max(sigma)))

    def chunk(a, b):
        # one row per source point and transform set, then per patch the rows in order: the same sums on every
        # device and run
        n = b - a
        rows = _moments(K * n, dev)
        if grid is None:
            wp.launch(_k.rigid_stats, dim=(K, n), inputs=[pp.src[a:b], pp.src_patch[a:b], pp.tgt, pp.tgt_start, Rw,
                                                          tw, sw], outputs=[rows], device=dev)
        else:
            wp.launch(_k.rigid_stats_cutoff, dim=(K, n), inputs=[grid.id, pp.src[a:b], pp.src_patch[a:b], pp.tgt, Rw,
                                                               tw, sw, float(reach)], outputs=[rows], device=dev)
        outs = _moments(K * P, dev)
        wp.launch(_k.sum_rows, dim=(K, P), inputs=[pp.src_start, int(a), int(n), rows], outputs=[outs], device=dev)
        parts[a] = [o.numpy().astype(np.float64) for o in (outs.w, outs.sx, outs.sy, outs.sxy, outs.inliers)]

    run_split(dev, pp.src.shape[0], chunk, min_chunk=1024, module=_k)
    order = [parts[a] for a in sorted(parts)]       # a fixed order: the same sums every run
    W, sx, sy, sxy, inl = (sum(p[i] for p in order) for i in range(5))
    return (W.reshape(*lead, P), sx.reshape(*lead, P, 3), sy.reshape(*lead, P, 3), sxy.reshape(*lead, P, 3, 3),
            inl.reshape(*lead, P))


def _procrustes(W, sx, sy, sxy):
    """Weighted Kabsch: the R, t minimising sum w_ij |R x_i + t - y_j|^2 from the moments. Shapes (P, ...)."""
    Wc = np.maximum(W, 1e-30)[:, None]
    xb, yb = sx / Wc, sy / Wc
    H = sxy - W[:, None, None] * xb[:, :, None] * yb[:, None, :]
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("pji,pkj->pik", Vt, U)))
    D = np.tile(np.eye(3), (len(W), 1, 1))
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    R = np.einsum("pji,pjk,plk->pil", Vt, D, U)
    t = yb - np.einsum("pij,pj->pi", R, xb)
    return R, t


def register_rigid(pp: PatchPairs, sigmas, *, iterations: int = 8, accel=(1.0, 2.0, 4.0), stiffness: float = 0.0,
                   R0=None, t0=None, reach: float | None = 3.0):
    """Register every source patch onto its target over the sigma schedule ``sigmas`` (coarse to fine, in the
    patches' normalised units).

    stiffness mu >= 0 adds the prior mu * (W/m) * sum_i |R x_i + t - x_i|^2 / (4 sigma^2): motion that the
    geometry does not constrain (sliding along smooth skin) stays at the initial estimate, while motion it does
    constrain (along the normal, across features) follows the data.
    reach: Gauss transforms sum only the pairs within reach * 2 sigma, found on a patch-grouped hash grid (their
    weights are above exp(-reach^2)); None sums every pair.
    Returns R (P, 3, 3), t (P, 3) float64 (x -> R x + t), and the inlier fraction (P,): the share of source points
    with a target within 2 sigma of the finest scale after registration.
    """
    P = pp.count
    R = np.tile(np.eye(3), (P, 1, 1)) if R0 is None else np.array(R0, np.float64)
    t = np.zeros((P, 3)) if t0 is None else np.array(t0, np.float64)
    m = np.maximum(pp.m, 1).astype(np.float64)
    use_prior = stiffness > 0 and pp.src_sum is not None

    def objective(W, R_, t_, a, sig):
        if not use_prior:
            return W
        S = pp.src_outer
        rss = (2 * np.trace(S, axis1=1, axis2=2) - 2 * np.einsum("pij,pji->p", R_, S)
               + 2 * np.einsum("pi,pi->p", t_, np.einsum("pij,pj->pi", R_, pp.src_sum) - pp.src_sum) + m * (t_ * t_).sum(1))
        return W - a * rss / (4 * sig * sig)

    for s in sigmas:
        sig = np.full(P, s)
        W, sx, sy, sxy, _ = _stats(pp, R, t, sig, reach)
        a = stiffness * W / m if use_prior else np.zeros(P)
        J = objective(W, R, t, a, s)
        for _ in range(iterations):
            ok = W > 1e-12
            if use_prior:
                R1, t1 = _procrustes(W + a * m, sx + a[:, None] * pp.src_sum, sy + a[:, None] * pp.src_sum,
                                     sxy + a[:, None, None] * pp.src_outer)
            else:
                R1, t1 = _procrustes(W, sx, sy, sxy)
            # The MM step is monotone but slow along weakly constrained (sliding) directions; try it
            # over-relaxed too and keep, per patch, whichever raises the objective most.
            dw = _log_so3(np.einsum("pij,pkj->pik", R1, R))
            dt = t1 - t
            bestJ, bestR, bestt = np.where(ok, -np.inf, J), R.copy(), t.copy()
            best_stats = [W.copy(), sx.copy(), sy.copy(), sxy.copy()]
            steps = [(np.einsum("pij,pjk->pik", _exp_so3(k * dw), R), t + k * dt) for k in accel]
            every = _stats(pp, np.stack([r_ for r_, _ in steps]), np.stack([t_ for _, t_ in steps]), sig, reach)
            for i, (Rk, tk) in enumerate(steps):
                st = [x[i] for x in every[:4]]
                Jk = objective(st[0], Rk, tk, a, s)
                better = ok & (Jk > bestJ)
                bestJ = np.where(better, Jk, bestJ)
                bestR[better], bestt[better] = Rk[better], tk[better]
                for dst, src in zip(best_stats, st):
                    dst[better] = src[better]
            R, t, J = bestR, bestt, bestJ
            W, sx, sy, sxy = best_stats
    _, _, _, _, inl = _stats(pp, R, t, np.full(P, sigmas[-1]), reach)
    return R, t, inl / np.maximum(pp.m, 1)


def _hat(w):
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return K


def _exp_so3(w):
    """Rodrigues: rotation matrices (P, 3, 3) of rotation vectors (P, 3)."""
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = _hat(w)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(th > 1e-12, np.sin(th) / th, 1.0)
        b = np.where(th > 1e-12, (1 - np.cos(th)) / (th * th), 0.5)
    return np.eye(3) + a * K + b * (K @ K)


def _log_so3(R):
    """Rotation vectors (P, 3) of rotation matrices (P, 3, 3) (angles below pi)."""
    c = np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    s = np.where(th > 1e-9, th / (2 * np.sin(np.maximum(th, 1e-9))), 0.5)
    return v * s[:, None]


def rigid_cost_and_gradient(pp: PatchPairs, R: np.ndarray, t: np.ndarray, sigma: float):
    """The rigid GMM L2 cost C (P,) and its analytic gradients with respect to the translation (P, 3) and to a
    left rotation increment omega (R <- exp([omega]x) R), (P, 3).

    C = -1/(m n) sum_ij exp(-|R x_i + t - y_j|^2 / (4 sigma^2)).
    """
    P = pp.count
    W, sx, sy, sxy, _ = _stats(pp, R, t, np.full(P, sigma))
    norm = 1.0 / (pp.m * pp.n)
    c = 1.0 / (2.0 * sigma * sigma)
    Rsx = np.einsum("pij,pj->pi", R, sx)
    g_t = norm[:, None] * c * (Rsx + W[:, None] * t - sy)
    # sum_ij w (R x_i) x (z_i - y_j) = (R sx) x t - sum_ij w (R x_i) x y_j ; the last from A = R sxy
    A = np.einsum("pij,pjk->pik", R, sxy)
    cross_xy = np.stack([A[:, 1, 2] - A[:, 2, 1], A[:, 2, 0] - A[:, 0, 2], A[:, 0, 1] - A[:, 1, 0]], 1)
    g_w = norm[:, None] * c * (np.cross(Rsx, t) - cross_xy)
    return -norm * W, g_t, g_w
