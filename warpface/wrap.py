"""Wrapping a template mesh onto a scan so that each vertex lands on its anatomical counterpart.

Optimal-step non-rigid ICP (Amberg, Romdhani and Vetter 2007): every template vertex i carries an affine map X_i
(4, 3) and the wrapped vertex is [v_i, 1] X_i. One wrap minimises, for a stiffness alpha relaxed from stiff to
soft,

    sum_i w_i |[v_i, 1] X_i - u_i|^2 + alpha^2 sum_(i,j) |G (X_i - X_j)|^2 + beta^2 sum_l |[v_l, 1] X_l - m_l|^2

    + c sum_s |[v_k(s), 1] X_k(s) - s|^2

where u_i is the foot of the wrapped vertex on its nearest scan point's tangent plane (the normal-aware data
term: at each stiffness's fixed point the data pulls only along the scan normal, so the skin does not slide to the
nearest point), the sum over (i, j) runs over the mesh edges, G = diag(1, 1, 1, gamma) weighs the maps' translation
against their linear part, and m_l are the landmarks (each a barycentric point of the template). A stiff map is
close to one affine map for the whole face, so the landmarks place it; as alpha falls it bends to the scan's
shape while neighbouring vertices keep similar local maps, which is what keeps correspondence where nearest-point
fitting keeps only contact.

The last sum, optional, is the scan's side of the matching (the coverage term, weight c): the scan samples s that
no wrapped vertex covers (their nearest vertex k(s), facing the same way, farther than that vertex's mean edge)
pull that vertex onto them. The template's matches see only where the template is; where the stiff map leaves
part of the face uncovered, where the surface turns away (the jaw's sides, under the chin), only the scan can say
so, and the pull gives the stiff rounds proportions that the softer ones then keep. Samples whose vertex lies
within BORDER_RINGS rings of the template's open border do not pull: a scan that reaches past the template's
border (a neck or ears the template leaves out) must not stretch it.

Per-vertex work (nearest scan points and normals, weights) runs on Warp; the sparse normal equations, (4V, 4V)
with three right-hand sides, are solved on the host by scipy's sparse LU.
"""
from __future__ import annotations

import numpy as np

from .errors import WarpfaceError

__all__ = ["wrap_to_scan", "surface_landmarks", "STIFFNESS", "HELD_WEIGHT"]

# alpha, from an almost affine map to a soft one, in the normalised frame (unit RMS radius); the landmark weight
# falls with it so that, once the scan holds the shape, the landmarks' noise does not bend it
STIFFNESS = (100.0, 50.0, 25.0, 12.0, 6.0, 3.0, 1.5)
# ... except for the held landmarks, which keep HELD_WEIGHT times the first weight through the whole schedule: the
# data term pulls only along the scan's normal, so on smooth skin the landmarks are all that says where along the
# surface a vertex belongs, and faded they let it slide back towards the stiff map's placement. Lip landmarks are
# better faded (warpface.template): held, their noise bends the lips' vertices across the mouth's opening.
HELD_WEIGHT = 4.0
GAMMA = 0.1                 # translation against the linear part of each map (normalised units): a map may move
                            # freely, but not change its shape, which is what keeps neighbours corresponding
MIN_COS = 0.5               # a scan point counts only if its normal is within 60 degrees of the vertex's
# the coverage term's scan samples, and the rings of the template's open border whose vertices it leaves alone
COVERAGE_SAMPLES = 30_000
BORDER_RINGS = 2


def surface_landmarks(points: np.ndarray, triangles: np.ndarray, landmarks: np.ndarray, *, device: str):
    """Each landmark (L, 3) as a barycentric point of the mesh (points (V, 3), triangles (F, 3)): (corners (L, 3)
    int64 vertex indices, weights (L, 3) float64), the closest surface point's.
    """
    from .render import MeshCaster
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    face, uv = MeshCaster(np.asarray(points, np.float32), tri, device=device).closest(landmarks)
    if (face < 0).any():
        raise WarpfaceError("a template landmark has no closest point on the template mesh")
    uv = uv.astype(np.float64)
    # Warp's barycentric convention: p = u p0 + v p1 + (1 - u - v) p2
    return tri[face], np.stack([uv[:, 0], uv[:, 1], 1.0 - uv.sum(1)], axis=1)


def _affine_rows(weights: np.ndarray, corners: np.ndarray, V4: np.ndarray, n_vertices: int):
    """Sparse rows (R, 4V): row r is sum_k weights[r, k] [v_corner, 1] placed at that corner's four columns."""
    from scipy import sparse
    R, K = corners.shape
    rows = np.repeat(np.arange(R), K * 4)
    cols = (corners[:, :, None] * 4 + np.arange(4)).reshape(-1)
    vals = (weights[:, :, None] * V4[corners]).reshape(-1)
    return sparse.csr_matrix((vals, (rows, cols)), shape=(R, 4 * n_vertices))


def wrap_to_scan(points: np.ndarray, triangles: np.ndarray, landmarks: np.ndarray, targets: np.ndarray,
                 scan: np.ndarray, *, device: str, stiffness=STIFFNESS, landmark_weight: float = 1.0,
                 gamma: float | None = None, iterations: int = 3, reach: float | None = None,
                 held: np.ndarray | None = None, coverage: float, progress=None) -> np.ndarray:
    """Wrap a template onto a scan: points (V, 3) and triangles (F, 3) of the template, its landmarks (L, 3) and
    where they are on the scan, targets (L, 3) (NaN: not seen), scan (N, 3) points, all in the same units.

    stiffness: the alpha schedule (normalised frame); gamma: the maps' translation weight (default GAMMA);
    iterations: correspondence rounds per stiffness; reach: a
    vertex farther than this from its nearest scan point has no data term (default: 10 scan spacings), so where the
    scan has nothing (beyond its border, inside the mouth) the stiffness carries the vertex with its neighbours.
    held: optional (L,) bool, the landmarks whose weight stays HELD_WEIGHT x landmark_weight through the schedule
    (default none: every landmark's weight falls with the stiffness).
    coverage: the coverage term's weight, an uncovered scan sample's per unit of skin against the template's own
    matches (module docstring; TemplateSettings.coverage; 0 = the template's matches alone).
    progress: optional callable, advanced once per round.
    Returns (V, 3) float64, the wrapped vertices.
    """
    from scipy import sparse
    from scipy.sparse.linalg import splu

    from .geometry import border_vertices, mesh_edges, vertex_normals
    from .insertion import inlier_mask
    from .nearest import PointIndex

    P = np.asarray(points, np.float64)
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    ok = np.isfinite(np.asarray(targets, np.float64)).all(1) & np.isfinite(np.asarray(landmarks, np.float64)).all(1)
    if ok.sum() < 4:
        raise WarpfaceError(f"the template wrap needs at least 4 landmarks seen in both, found {int(ok.sum())}")
    # the normalised frame: the stiffness schedule and gamma mean the same on any face, in any units
    centre = P.mean(0)
    scale = float(np.sqrt(((P - centre) ** 2).sum(1).mean()))
    Vn = (P - centre) / scale
    V4 = np.concatenate([Vn, np.ones((len(P), 1))], axis=1)
    S = np.asarray(scan, np.float32)
    index = PointIndex(S, device=device)
    keep = inlier_mask(index, index.cell / 3.0)        # stray points have no skin around them
    if 0 < keep.sum() < len(S):
        S = S[keep]
        index = PointIndex(S, device=device)
    Sn = (S.astype(np.float64) - centre) / scale
    limit = (float(reach) if reach else 10.0 * index.cell / 3.0)

    n = len(P)
    edges = mesh_edges(tri)
    M = sparse.csr_matrix((np.r_[np.ones(len(edges)), -np.ones(len(edges))],
                           (np.r_[np.arange(len(edges)), np.arange(len(edges))], np.r_[edges[:, 0], edges[:, 1]])),
                          shape=(len(edges), n))
    g = GAMMA if gamma is None else float(gamma)
    smooth = sparse.kron(M.T @ M, sparse.diags([1.0, 1.0, 1.0, g ** 2])).tocsr()
    corners, bary = surface_landmarks(P, tri, np.asarray(landmarks, np.float64)[ok], device=device)
    DL = _affine_rows(bary, corners, V4, n)
    UL = (np.asarray(targets, np.float64)[ok] - centre) / scale
    D = _affine_rows(np.ones((n, 1)), np.arange(n)[:, None], V4, n)

    # start from the best single affine map of the landmarks (the stiffest wrap without data)
    A, *_ = np.linalg.lstsq((bary[:, :, None] * V4[corners]).sum(1), UL, rcond=None)
    X = np.tile(A, (n, 1))                                                     # (4V, 3)
    # the scan's normals take the side of the template's (its winding), which the facing test below compares
    Q = D @ X
    _, k = PointIndex(Q.astype(np.float32), device=device).nearest(Sn.astype(np.float32))
    scan_n = index.oriented_normals(vertex_normals(Q[None], tri, device=device)[0][k.numpy()]).astype(np.float64)
    scan_n32 = scan_n.astype(np.float32)
    keep = np.zeros(int(ok.sum()), bool) if held is None else np.asarray(held, bool).reshape(-1)[ok]
    fade, hold = np.flatnonzero(~keep), np.flatnonzero(keep)
    LtL, LtU = DL[fade].T @ DL[fade], DL[fade].T @ UL[fade]                    # the landmark terms, fixed
    HtH, HtU = DL[hold].T @ DL[hold], DL[hold].T @ UL[hold]
    beta0 = landmark_weight * np.sqrt(n / max(int(ok.sum()), 1))               # landmarks weigh as much as the data
    held_beta2 = (HELD_WEIGHT * beta0) ** 2
    if coverage > 0:
        cover = np.random.default_rng(0).choice(len(S), size=min(COVERAGE_SAMPLES, len(S)), replace=False)
        near_border = border_vertices(tri, n)
        for _ in range(BORDER_RINGS):
            near_border[edges[near_border[edges[:, 0]] | near_border[edges[:, 1]]].ravel()] = True
        pulls = ~near_border
    for alpha in stiffness:
        beta = beta0 * alpha / stiffness[0]
        for _ in range(iterations):
            Q = D @ X                                                          # (V, 3) wrapped, normalised
            qn = vertex_normals(Q[None], tri, device=device)[0]
            d, j = index.nearest((Q * scale + centre).astype(np.float32),
                                 facing=(qn.astype(np.float32), scan_n32, MIN_COS))
            d, j = d.numpy().astype(np.float64), j.numpy()
            hit = (j >= 0) & (d <= limit)
            jj = np.where(hit, j, 0)
            nrm = scan_n[jj]
            foot = Q - ((Q - Sn[jj]) * nrm).sum(1, keepdims=True) * nrm
            w = hit.astype(np.float64)
            W = sparse.diags(w)
            K = (alpha ** 2) * smooth + D.T @ W @ D + (beta ** 2) * LtL + held_beta2 * HtH
            rhs = D.T @ (w[:, None] * foot) + (beta ** 2) * LtU + held_beta2 * HtU
            if coverage > 0:
                v, rows = _uncovered(Q * scale + centre, qn, edges, S[cover], scan_n32[cover], pulls, limit,
                                     device=device)
                if len(v):
                    # a sample stands for 1/len(cover) of the scan, a matched vertex for 1/hit.sum() of it
                    wc = coverage * max(int(hit.sum()), 1) / len(cover)
                    Dc = D[v]
                    K = K + wc * (Dc.T @ Dc)
                    rhs = rhs + wc * (Dc.T @ Sn[cover[rows]])
            X = splu(K.tocsc()).solve(rhs)
            if progress is not None:
                progress()
    return (D @ X) * scale + centre


def _uncovered(Q: np.ndarray, normals: np.ndarray, edges: np.ndarray, samples: np.ndarray, sample_normals: np.ndarray,
               pulls: np.ndarray, limit: float, *, device: str) -> tuple[np.ndarray, np.ndarray]:
    """The scan samples that no vertex covers, and the vertex each pulls: (vertex (P,), sample row (P,)) int64.

    Q (V, 3) the wrapped vertices and normals (V, 3); samples (S, 3) and sample_normals (S, 3) float32; pulls (V,)
    bool, the vertices that may be pulled; limit: the reach beyond which a sample has no vertex. A sample is
    uncovered when its nearest vertex facing its way is farther than that vertex's mean edge.
    """
    from .nearest import PointIndex

    lengths = np.linalg.norm(Q[edges[:, 0]] - Q[edges[:, 1]], axis=1)
    n = len(Q)
    mean_edge = (np.bincount(edges[:, 0], lengths, n) + np.bincount(edges[:, 1], lengths, n)) / np.maximum(
        np.bincount(edges[:, 0], None, n) + np.bincount(edges[:, 1], None, n), 1)
    d, j = PointIndex(Q.astype(np.float32), device=device).nearest(samples, facing=(sample_normals,
                                                                                    normals.astype(np.float32), MIN_COS))
    d, j = d.numpy().astype(np.float64), j.numpy().astype(np.int64)
    jj = np.where(j >= 0, j, 0)
    keep = (j >= 0) & (d <= limit) & (d > mean_edge[jj]) & pulls[jj]
    return jj[keep], np.flatnonzero(keep)
