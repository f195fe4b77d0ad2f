"""Surface helpers shared by every stage: mesh topology, the spacing of a surface sample, vertex normals.

Shapes: points (N, 3) or (T, N, 3) in stage units; triangles (F, 3) int.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .kernels import geometry as _geo

__all__ = ["Topology", "UVSet", "border_vertices", "bounds", "frame_sums", "mesh_edges", "ring_average",
           "spacing_from_bounds", "surface_spacing", "vertex_normals"]


@dataclass(frozen=True, eq=False)
class Topology:
    """Mesh topology in USD order: counts (F,) int32, indices (sum counts,) int32."""

    counts: np.ndarray
    indices: np.ndarray

    def triangles(self) -> np.ndarray:
        """Fan triangulation (F', 3) int64 of every polygon."""
        counts = self.counts.astype(np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        tris = []
        for k in range(3, int(counts.max(initial=3)) + 1):
            sel = starts[counts == k]
            for j in range(1, k - 1):
                tris.append(np.stack([self.indices[sel], self.indices[sel + j], self.indices[sel + j + 1]], 1))
        return np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64)


@dataclass(frozen=True, eq=False)
class UVSet:
    """A mesh's texture coordinates as USD stores them: values (U, 2) float32, interpolation ('vertex' or
    'faceVarying') and indices (I,) int32 or None.
    """

    values: np.ndarray
    interpolation: str
    indices: np.ndarray | None = None


def bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The bounding box (lo (3,), hi (3,)) of points (P, 3), in their dtype; NaN where a column holds one.

    Reduced column by column: numpy reduces a narrow (P, 3) array along its long axis many times more slowly than
    it reduces each of its three columns.
    """
    p = np.asarray(points)
    return (np.array([p[:, i].min() for i in range(p.shape[1])], p.dtype),
            np.array([p[:, i].max() for i in range(p.shape[1])], p.dtype))


def surface_spacing(points: np.ndarray) -> float:
    """Typical spacing of a surface sample (P, 3): sqrt(area / P), the area from the two largest bounding-box
    extents; 1 for fewer than two points.
    """
    if len(points) < 2:
        return 1.0
    return spacing_from_bounds(*bounds(points), len(points))


def spacing_from_bounds(lo: np.ndarray, hi: np.ndarray, n: int) -> float:
    """``surface_spacing`` of n points whose bounding box is lo, hi (3,)."""
    if n < 2:
        return 1.0
    ext = np.sort(np.asarray(hi) - np.asarray(lo))[::-1]
    area = max(ext[0] * max(ext[1], 1e-9), 1e-12)
    return float(np.sqrt(area / int(n)))


def _triangle_sides(triangles: np.ndarray) -> np.ndarray:
    """The sides (3F, 2) int64 of triangles (F, 3), lower vertex first: an edge once per triangle it bounds."""
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    return np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)


def mesh_edges(triangles: np.ndarray) -> np.ndarray:
    """The edges (E, 2) int64 of triangles (F, 3), each once, lower vertex first, sorted."""
    return np.unique(_triangle_sides(triangles), axis=0)


def border_vertices(triangles: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: the vertices on the open border of triangles (F, 3), those of an edge that bounds one triangle."""
    edges, count = np.unique(_triangle_sides(triangles), axis=0, return_counts=True)
    out = np.zeros(n, bool)
    out[edges[count == 1].ravel()] = True
    return out


def ring_average(triangles: np.ndarray, n: int):
    """The (n, n) scipy CSR matrix that takes per-vertex values (n, ...) to the mean over each vertex's 1-ring on
    triangles (F, 3): one umbrella operator, each neighbour weighed equally. A vertex on no triangle keeps its
    own value.
    """
    from scipy import sparse
    e = mesh_edges(triangles)
    e = e[e[:, 0] != e[:, 1]]
    i, j = np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]]
    deg = np.bincount(i, minlength=n).astype(np.float64)
    alone = np.flatnonzero(deg == 0)
    i, j = np.r_[i, alone], np.r_[j, alone]
    deg[alone] = 1.0
    return sparse.csr_matrix((1.0 / deg[i], (i, j)), shape=(n, n))


def vertex_normals(points: np.ndarray, triangles: np.ndarray, *, device: str) -> np.ndarray:
    """Area-weighted unit vertex normals (T, N, 3) float32 of points (T, N, 3) on triangles (F, 3)."""
    T, N, _ = points.shape
    p = wp.array(np.ascontiguousarray(points, np.float32), dtype=wp.vec3, device=device)
    tri = wp.array(np.ascontiguousarray(triangles, np.int32), dtype=wp.vec3i, device=device)
    flat = np.asarray(triangles, np.int64).reshape(-1)
    order = np.argsort(flat, kind="stable")                     # each vertex's triangles, in triangle order
    start = np.concatenate([[0], np.cumsum(np.bincount(flat, minlength=N)[:N])]).astype(np.int32)
    inc = wp.array((order // 3).astype(np.int32), dtype=wp.int32, device=device)
    out = wp.empty((T, N), dtype=wp.vec3, device=device)
    wp.launch(_geo.vertex_normals, dim=(T, N), inputs=[p, tri, wp.array(start, dtype=wp.int32, device=device), inc],
              outputs=[out], device=device)
    wp.launch(_geo.normalize_vec3, dim=(T, N), inputs=[out], device=device)
    return out.numpy()


# lanes a frame is split into for frame_sums: enough threads to fill a GPU for a few frames, few enough partial sums
SUM_LANES = 256


def frame_sums(values: wp.array, frames: int) -> np.ndarray:
    """(frames, 2) float64 sums of values (frames * n,) float32 per frame, and of their squares, summed on the
    values' device in a fixed order (the same bits on every run).
    """
    n = values.shape[0] // max(frames, 1)
    part = wp.empty((frames, SUM_LANES, 2), dtype=wp.float64, device=values.device)
    wp.launch(_geo.frame_sums, dim=(frames, SUM_LANES), inputs=[values, n], outputs=[part], device=values.device)
    return part.numpy().sum(1)
