"""The mouth's slit, for deformations that let touching lips part.

At rest the upper and lower lips touch, so a Euclidean RBF gives both the same motion and leaves the inner lips
in the gap when the mouth opens. :class:`LipSplit` gives every point a fourth coordinate, the lip coordinate:
``depth`` times its signed side of the slit (+1 above, -1 below, tapering to 0 at the mouth corners and away from the mouth):
distances across the slit grow by up to 2 ``depth`` while a Gaussian in four dimensions stays positive definite. The RBF distances
(warpface.rbf) then run in (x, y, z, lip coordinate).

Landmark ids are the iBUG 68-point indices (chin 8, nose bridge 27, inner lip 60-67). Lengths in stage units.
"""
from __future__ import annotations

import heapq

import numpy as np

from . import ibug
from .geometry import mesh_edges

__all__ = ["LipSplit", "lip_labels"]

_NEEDED = (ibug.CHIN, ibug.NOSE_BRIDGE) + ibug.INNER_LIP
_UPPER_OUTER, _LOWER_OUTER = ibug.UPPER_OUTER_LIP, ibug.LOWER_OUTER_LIP


class LipSplit:
    """The slit of the reference frame's inner-lip landmarks.

    landmarks: (K, 3) reference-frame key points with ids (K,). depth: the lip coordinate's scale; reach: the split
    fades out over 2.5 reach above and below the slit (along it, it tapers to 0 at the corners).
    """

    def __init__(self, landmarks: np.ndarray, ids: np.ndarray, *, depth: float, reach: float):
        pos = {int(i): np.asarray(p, np.float64) for i, p in zip(ids, landmarks) if np.isfinite(p).all()}
        self.depth, self.reach = float(depth), float(reach)
        up = pos[27] - pos[8]
        self.up = up / np.linalg.norm(up)
        right = pos[64] - pos[60]
        right = right - self.up * (right @ self.up)
        self.half = np.linalg.norm(right) / 2
        self.right = right / np.linalg.norm(right)
        # the slit: the corners and the midpoints of facing inner-lip landmarks, left to right
        mid = np.array([pos[60], (pos[61] + pos[67]) / 2, (pos[62] + pos[66]) / 2, (pos[63] + pos[65]) / 2, pos[64]])
        self.centre = mid.mean(0)
        self.xs = (mid - self.centre) @ self.right
        self.hs = (mid - self.centre) @ self.up
        # how sharply the side flips across the slit: 3 % of the mouth's width (about 1.5 mm)
        self.soft = 0.03 * (2 * self.half)

    @classmethod
    def from_keypoints(cls, landmarks: np.ndarray, ids: np.ndarray, *, depth: float,
                       reach: float) -> LipSplit | None:
        """The split, or None when the landmarks it needs (iBUG ids 8, 27, 60-67) are not all there."""
        have = {int(i) for i, p in zip(ids, landmarks) if np.isfinite(p).all()}
        if depth <= 0 or not set(_NEEDED) <= have:
            return None
        return cls(landmarks, ids, depth=depth, reach=reach)

    def side(self, points: np.ndarray, normals: np.ndarray | None = None,
             labels: np.ndarray | None = None) -> np.ndarray:
        """(N,) float64 in [-1, 1]: +1 above the slit, -1 below, 0 far from the mouth; points (N, 3).

        Within about 3 mm of the slit the position does not say which lip a point belongs to (a fitted template's
        inner lips touch and cross), so there, where given, something else decides:
        labels: (N,) +1 upper lip, -1 lower, 0 unknown: the lip a mesh vertex belongs to along its surface
        (:func:`lip_labels`); it decides wherever it is not 0;
        normals: (N, 3) unit surface normals (a template mesh's), for the points without a label: the upper
        lip's inner surface faces down, the lower lip's up.
        """
        d = np.asarray(points, np.float64) - self.centre
        u = d @ self.right
        h = d @ self.up - np.interp(u, self.xs, self.hs)
        # the lips part most at the middle and not at all at the corners, where they join: the split tapers like
        # the opening of an elliptical mouth, and fades away from the slit
        fade = np.sqrt(np.clip(1 - (u / self.half) ** 2, 0, 1)) * np.clip(1 - np.abs(h) / (2.5 * self.reach), 0, 1)
        s = np.tanh(h / self.soft)
        band = np.clip((2.4 * self.soft - np.abs(h)) / (0.7 * self.soft), 0, 1)
        known = np.zeros(len(s), bool) if labels is None else np.asarray(labels) != 0
        if normals is not None:
            n_up = np.asarray(normals, np.float64) @ self.up
            a = band * np.clip(np.abs(n_up) / 0.2, 0, 1) * ~known
            s = (1 - a) * s - a * np.sign(n_up)
        if labels is not None:
            a = band * known
            s = (1 - a) * s + a * np.sign(np.asarray(labels, np.float64))
        return s * fade

    def coordinate(self, points: np.ndarray, normals: np.ndarray | None = None,
                   labels: np.ndarray | None = None) -> np.ndarray:
        """(N,) float64: the lip coordinate, depth * side (normals and labels as in :meth:`side`)."""
        return self.depth * self.side(points, normals, labels)


def lip_labels(points: np.ndarray, triangles: np.ndarray, landmarks: np.ndarray, ids: np.ndarray) -> np.ndarray | None:
    """Which lip each vertex of a mesh belongs to, along its surface: (V,) int8, +1 upper, -1 lower, 0 neither
    reached; or None when the landmarks lack iBUG ids 49-53 or 55-59.

    points (V, 3), triangles (F, 3), landmarks (L, 3) on the mesh with iBUG ids (L,). Each vertex takes the lip of
    the nearer vermilion border, nearer by edge-path length over the mesh. The upper and lower lips meet only at
    the mouth corners (or deep inside the mouth), so the path from one lip's inner surface to the other lip goes
    round a corner: the label holds where the lips touch and cross in space and a fitted template's normals are
    folded (an upper-lip vertex whose normal faces up would go down with an opening jaw).
    """
    pos = {int(i): np.asarray(p, np.float64) for i, p in zip(ids, landmarks) if np.isfinite(p).all()}
    if not all(k in pos for k in _UPPER_OUTER + _LOWER_OUTER):
        return None
    P = np.asarray(points, np.float64)
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    edges = mesh_edges(tri)
    length = np.linalg.norm(P[edges[:, 0]] - P[edges[:, 1]], axis=1)
    # adjacency in CSR form: both directions of every edge, sorted by source vertex
    src = np.concatenate([edges[:, 0], edges[:, 1]])
    dst = np.concatenate([edges[:, 1], edges[:, 0]])
    w = np.concatenate([length, length])
    order = np.argsort(src, kind="stable")
    dst, w = dst[order], w[order]
    start = np.concatenate([[0], np.cumsum(np.bincount(src, minlength=len(P)))])

    # one Dijkstra from both borders at once: each vertex takes the label of the border that reaches it first
    d = np.full(len(P), np.inf)
    out = np.zeros(len(P), np.int8)
    heap = []
    for label, lm in ((1, _UPPER_OUTER), (-1, _LOWER_OUTER)):
        for k in lm:
            v = int(((P - pos[k]) ** 2).sum(1).argmin())
            d[v], out[v] = 0.0, label
            heap.append((0.0, v, label))
    heapq.heapify(heap)
    while heap:
        dv, v, label = heapq.heappop(heap)
        if dv > d[v]:
            continue
        for e in range(start[v], start[v + 1]):
            nd = dv + w[e]
            if nd < d[dst[e]]:
                d[dst[e]], out[dst[e]] = nd, label
                heapq.heappush(heap, (nd, int(dst[e]), label))
    return out
