"""Batched local rigid GMM L2 registration (Jian & Vemuri 2011) of small patch pairs, on Warp.

Each patch pair (source x_i, i < m; target y_j, j < n) is registered by maximising the Gauss-transform
cross term of the L2 distance between the two mixtures, over a coarse-to-fine schedule of sigma. Every step
is a majorise-minimise update: one kernel gathers the Gauss-weighted moments of all pairs on the fly, another
solves each patch's weighted Procrustes problem (a float64 3x3 SVD) that increases the objective; the loop stays
on the device, with no copy to the host until it ends.

Where the points carry a colour (a textured capture's per-point luminance), the mixtures live in (position,
lambda * colour), each patch's colours taken as contrast relative to their mean over the skin within one patch
radius of its centre: the pairs whose texture agrees weigh more, which holds a patch on smooth skin where its
texture matches instead of anywhere along the surface (Park, Zhou and Koltun 2017 do the same for ICP).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .device import run_split
from .kernels import gmm as _k

__all__ = ["PatchPairs", "make_patch_pairs", "patch_pairs", "register_rigid",
           "rigid_cost_and_gradient"]


@dataclass
class PatchPairs:
    """P patch pairs on one device. src (S,) vec3 with src_patch (S,) int32; tgt (U,) vec3 with tgt_start (P + 1,)."""

    src: wp.array
    src_patch: wp.array
    tgt: wp.array
    tgt_start: wp.array
    m: np.ndarray
    n: np.ndarray
    src_sum: wp.array | None = None         # (P,) vec3d: each patch's sum of source points (float64)
    src_outer: wp.array | None = None       # (P,) mat33d: and of their outer products
    tgt_patch: wp.array | None = None
    src_start: wp.array | None = None       # (P + 1,) int32 patch ranges of src
    src_colour: wp.array | None = None      # (S,) float32 each source row's colour, relative to its patch's mean
    tgt_colour: wp.array | None = None      # (U,) float32 and each target row's
    _grids: dict | None = None
    _no_colour: wp.array | None = None      # the colour term's placeholder where it is off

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


def make_patch_pairs(sources: list, targets: list, *, device: str, source_colours: list | None = None,
                     target_colours: list | None = None) -> PatchPairs:
    """PatchPairs from lists of (m_p, 3) and (n_p, 3) arrays (already normalised to a common frame), with each
    point's colour where given: lists of (m_p,) and (n_p,) arrays (any positive units: each patch's are taken
    relative to their mean within one unit of the origin).
    """
    m = np.array([len(s) for s in sources], np.int64)
    n = np.array([len(t) for t in targets], np.int64)
    src = np.concatenate([np.asarray(s, np.float32).reshape(-1, 3) for s in sources])
    tgt = np.concatenate([np.asarray(t, np.float32).reshape(-1, 3) for t in targets])

    def up(a, counts):
        return (wp.array(a, dtype=wp.vec3, device=device),
                wp.array(np.repeat(np.arange(len(counts), dtype=np.int32), counts), dtype=wp.int32, device=device))

    def values(v):
        return None if v is None else wp.array(np.concatenate([np.asarray(x, np.float32).ravel() for x in v]),
                                               dtype=float, device=device)

    return patch_pairs(*up(src, m), m, *up(tgt, n), n, src_colour=values(source_colours),
                       tgt_colour=values(target_colours))


def patch_pairs(src: wp.array, src_patch: wp.array, m: np.ndarray, tgt: wp.array, tgt_patch: wp.array,
                n: np.ndarray, *, src_colour: wp.array | None = None, tgt_colour: wp.array | None = None) -> PatchPairs:
    """PatchPairs of points already on the device and in each pair's common frame: sources src (sum m,) vec3 in
    patches of m (P,) points, in patch order, src_patch (sum m,) int32 the patch of each; targets tgt (sum n,) and
    tgt_patch likewise. Sums the sources' moments (the stiffness prior's) on the device.
    src_colour (sum m,), tgt_colour (sum n,) float32: each row's colour (both or neither), made relative to its
    patch's mean within one unit of the patch's origin in place (kernels.gmm.relative_rows).
    """
    device = str(src.device)
    m, n = np.asarray(m, np.int64), np.asarray(n, np.int64)
    P = len(m)
    src_start = wp.array(np.concatenate([[0], np.cumsum(m)]).astype(np.int32), dtype=wp.int32, device=device)
    src_sum = wp.empty(P, dtype=wp.vec3d, device=device)
    src_outer = wp.empty(P, dtype=wp.mat33d, device=device)
    tgt_start = wp.array(np.concatenate([[0], np.cumsum(n)]).astype(np.int32), dtype=wp.int32, device=device)
    if P:
        wp.launch(_k.patch_moments, dim=P, inputs=[src, src_start], outputs=[src_sum, src_outer], device=device)
    if (src_colour is None) != (tgt_colour is None):
        raise ValueError("patch_pairs: colours for the sources and the targets, or for neither")
    if src_colour is not None:
        if src_colour.shape[0] != src.shape[0] or tgt_colour.shape[0] != tgt.shape[0]:
            raise ValueError(f"patch_pairs: {src_colour.shape[0]} source and {tgt_colour.shape[0]} target colours "
                             f"for {src.shape[0]} and {tgt.shape[0]} points")
        if P:
            for values, start, points in ((src_colour, src_start, src), (tgt_colour, tgt_start, tgt)):
                wp.launch(_k.relative_rows, dim=P, inputs=[start, points, values], device=device)
    return PatchPairs(src, src_patch, tgt, tgt_start, m, n, src_sum, src_outer, tgt_patch, src_start, src_colour,
                      tgt_colour)


def _moments(n: int, dev: str) -> _k.Moments:
    """Moments (n,) for W, sx, sy, sxy and the inlier count: per source point (rows) or per patch."""
    m = _k.Moments()
    m.w, m.sx, m.sy = wp.empty(n, dtype=float, device=dev), wp.empty(n, dtype=wp.vec3, device=dev), \
        wp.empty(n, dtype=wp.vec3, device=dev)
    m.sxy, m.inliers = wp.empty(n, dtype=wp.mat33, device=dev), wp.empty(n, dtype=float, device=dev)
    return m


def _moments64(n: int, dev: str) -> _k.Moments64:
    """Moments64 (n,), uninitialised."""
    m = _k.Moments64()
    m.w, m.sx, m.sy = wp.empty(n, dtype=wp.float64, device=dev), wp.empty(n, dtype=wp.vec3d, device=dev), \
        wp.empty(n, dtype=wp.vec3d, device=dev)
    m.sxy, m.inliers = wp.empty(n, dtype=wp.mat33d, device=dev), wp.empty(n, dtype=wp.float64, device=dev)
    return m


def _colour(pp: PatchPairs, a: int, b: int, scale: float) -> _k.Colour:
    """The colour term of source rows a..b (a chunk of the launch) at colour scale lambda (0 or no colours: off,
    the kernels then read neither array: one placeholder per patch set, not an allocation per Gauss transform).
    """
    c = _k.Colour()
    if scale > 0 and pp.src_colour is not None:
        c.src, c.tgt, c.scale2 = pp.src_colour[a:b], pp.tgt_colour, float(scale * scale)
        return c
    if pp._no_colour is None:
        pp._no_colour = wp.zeros(1, dtype=float, device=str(pp.src.device))
    c.src, c.tgt, c.scale2 = pp._no_colour, pp._no_colour, 0.0
    return c


def _device_stats(pp: PatchPairs, Rw: wp.array, tw: wp.array, sw: wp.array, reach: float | None, sigma_max: float,
                  out: _k.Moments64 | None = None, colour: float = 0.0) -> _k.Moments64:
    """Per-patch moments (K * P,) float64 on the device under K transform sets Rw, tw (K * P,) float32 (set k's
    patch p at k * P + p), sigma sw (P,); reach: sum only pairs within reach * 2 sigma (None: all); colour: the
    colour coordinate's scale lambda in the patches' units per unit of relative contrast (0: position only).
    """
    dev = str(pp.src.device)
    P = pp.count
    K = Rw.shape[0] // max(P, 1)
    grid = pp.grid(float(reach * 2.0 * sigma_max)) if reach is not None and pp.tgt_patch is not None else None
    parts = {}

    def chunk(a, b):
        # one row per source point and transform set, then per patch the rows in order: the same sums on every
        # device and run
        n = b - a
        rows = _moments(K * n, dev)
        col = _colour(pp, a, b, colour)
        if grid is None:
            wp.launch(_k.rigid_stats, dim=(K, n), inputs=[pp.src[a:b], pp.src_patch[a:b], pp.tgt, pp.tgt_start, Rw,
                                                          tw, sw, col], outputs=[rows], device=dev)
        else:
            wp.launch(_k.rigid_stats_cutoff, dim=(-(-K // 2), n), inputs=[grid.id, pp.src[a:b], pp.src_patch[a:b],
                                                                         pp.tgt, Rw, tw, sw, float(reach), K, col],
                      outputs=[rows], device=dev)
        parts[a] = _moments(K * P, dev)
        wp.launch(_k.sum_rows, dim=(K, P), inputs=[pp.src_start, int(a), int(n), rows], outputs=[parts[a]],
                  device=dev)

    run_split(dev, pp.src.shape[0], chunk, min_chunk=1024, module=_k)
    out = out if out is not None else _moments64(K * P, dev)
    for i, a in enumerate(sorted(parts)):       # a fixed order: the same sums every run
        wp.launch(_k.add_moments, dim=K * P, inputs=[parts[a], int(i == 0)], outputs=[out], device=dev)
    return out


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
    m = _device_stats(pp, Rw, tw, sw, reach, float(np.max(sigma)))
    return (m.w.numpy().reshape(*lead, P), m.sx.numpy().reshape(*lead, P, 3), m.sy.numpy().reshape(*lead, P, 3),
            m.sxy.numpy().reshape(*lead, P, 3, 3), m.inliers.numpy().reshape(*lead, P))


def register_rigid(pp: PatchPairs, sigmas, *, iterations: int = 8, accel=(1.0, 2.0, 4.0), stiffness: float = 0.0,
                   R0=None, t0=None, reach: float | None = 3.0, colour: float = 0.0):
    """Register every source patch onto its target over the sigma schedule ``sigmas`` (coarse to fine, in the
    patches' normalised units).

    stiffness mu >= 0 adds the prior mu * (W/m) * sum_i |R x_i + t - x_i|^2 / (4 sigma^2): motion that the
    geometry does not constrain (sliding along smooth skin) stays at the initial estimate, while motion it does
    constrain (along the normal, across features) follows the data.
    reach: Gauss transforms sum only the pairs within reach * 2 sigma, found on a patch-grouped hash grid (their
    weights are above exp(-reach^2)); None sums every pair.
    colour: lambda, the scale of the colour coordinate (in the patches' units per unit of contrast relative to the
    patch's mean) where ``pp`` has colours; 0 registers the positions alone.
    Returns R (P, 3, 3), t (P, 3) float64 (x -> R x + t), and the inlier fraction (P,): the share of source points
    with a target within 2 sigma of the finest scale after registration.
    """
    P = pp.count
    dev = str(pp.src.device)
    R = np.tile(np.eye(3), (P, 1, 1)) if R0 is None else np.array(R0, np.float64)
    t = np.zeros((P, 3)) if t0 is None else np.array(t0, np.float64)
    prior = _k.Prior()
    use_prior = stiffness > 0 and pp.src_sum is not None
    prior.mu = wp.float64(stiffness if use_prior else 0.0)
    prior.m = wp.array(np.maximum(pp.m, 1).astype(np.float64), dtype=wp.float64, device=dev)
    zeros = np.zeros((P, 3))
    prior.src_sum = pp.src_sum if use_prior else wp.array(zeros, dtype=wp.vec3d, device=dev)
    prior.src_outer = pp.src_outer if use_prior else wp.array(np.zeros((P, 3, 3)), dtype=wp.mat33d, device=dev)
    # the state on the device: transforms in float64 (and float32 for the Gauss transforms), moments, objective
    Rd, td = wp.array(R, dtype=wp.mat33d, device=dev), wp.array(t, dtype=wp.vec3d, device=dev)
    R32, t32 = wp.array(R.astype(np.float32), dtype=wp.mat33, device=dev), \
        wp.array(t.astype(np.float32), dtype=wp.vec3, device=dev)
    steps = wp.array(np.asarray(accel, np.float64), dtype=wp.float64, device=dev)
    K = len(accel)
    trial_R, trial_t = wp.empty(K * P, dtype=wp.mat33d, device=dev), wp.empty(K * P, dtype=wp.vec3d, device=dev)
    trial_R32, trial_t32 = wp.empty(K * P, dtype=wp.mat33, device=dev), wp.empty(K * P, dtype=wp.vec3, device=dev)
    state, trials = _moments64(P, dev), _moments64(K * P, dev)
    a, J = wp.empty(P, dtype=wp.float64, device=dev), wp.empty(P, dtype=wp.float64, device=dev)
    for s in sigmas:
        sw = wp.full(P, np.float32(s), dtype=float, device=dev)
        s64 = wp.float64(s)
        _device_stats(pp, R32, t32, sw, reach, float(s), out=state, colour=colour)
        wp.launch(_k.mm_begin, dim=P, inputs=[state, Rd, td, s64, prior], outputs=[a, J], device=dev)
        for _ in range(iterations):
            # The MM step is monotone but slow along weakly constrained (sliding) directions; it is tried
            # over-relaxed too, and per patch the trial that raises the objective most is kept.
            wp.launch(_k.mm_trials, dim=P, inputs=[state, Rd, td, a, prior, steps],
                      outputs=[trial_R, trial_t, trial_R32, trial_t32], device=dev)
            _device_stats(pp, trial_R32, trial_t32, sw, reach, float(s), out=trials, colour=colour)
            wp.launch(_k.mm_select, dim=P, inputs=[trials, trial_R, trial_t, K, a, s64, prior],
                      outputs=[state, Rd, td, J, R32, t32], device=dev)
    final = _device_stats(pp, R32, t32, wp.full(P, np.float32(sigmas[-1]), dtype=float, device=dev), reach,
                          float(sigmas[-1]), colour=colour)
    return Rd.numpy(), td.numpy(), final.inliers.numpy() / np.maximum(pp.m, 1)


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
