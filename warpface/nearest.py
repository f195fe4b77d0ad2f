"""Exact nearest-point queries on Warp hash grids, over one frame or many frames at once (grouped grids).

Shapes: targets (P, 3) stage units; queries (Q, 3); results (Q,) distances float32 and global target indices int32.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from .device import gpu_lanes, run_split
from .geometry import spacing_from_bounds, surface_spacing
from .kernels import nearest as _k

__all__ = ["PointIndex", "FrameIndex", "nearest", "spatial_order"]

# normal orientation (oriented_normals): neighbours within this many point spacings (about 20, as for the normals
# themselves); an edge whose offset changes by more than this share of its length (one spacing at least) over a
# motion joins two sheets, not one; and the weight of an edge's run along a normal against its normals' disagreement
ORIENT_SPACINGS = 2.5
ORIENT_MAX_STRAIN = 0.5
ORIENT_ACROSS_WEIGHT = 3.0
# A nearest-point query first looks one point spacing out (most tracked points lie within it of their scan), then
# doubles its radius r where it found nothing, or shrinks it to the nearest target an earlier round saw beyond its
# radius (a cell reaches past it), which then settles the query. Each round searches the grid whose cells are at
# least r / NEAREST_SPAN wide (the base grid at the least): on a surface, a box 2 r wide over cells w wide holds
# about (2 r + w)^2 / s^2 targets in (2 r / w + 1)^3 cells, and cells of about 2 r / 3 balance the two on a CPU (cells
# of 2 r, at most 2 x 2 x 2 of them, would walk about twice the targets). A GPU's warps wait on their slowest query
# either way, and there cells of r walk as fast as cells of 2 r and need one coarse grid fewer.
NEAREST_FIRST_SPACINGS = 1.0
NEAREST_SPAN = 1.5
NEAREST_SPAN_GPU = 1.0
# A grouped index searches each group (frame) in a grid of its own, this many cells a side at most: a grid shared by
# the frames would make each cell visit pick the query's frame out of every frame's points there (two binary
# searches a cell), and a frame's surface fills few of these cells, so their hashes rarely meet.
NEAREST_GROUP_DIMS = 64
# A query still unanswered at radius r (r/s point spacings) is far from its surface (past a scan's border, over a hole,
# or an outlier): the next round's box, its 2 x 2 x 2 cells up to 4 r wide cut by the surface, holds about
# 32 (r/s)^2 targets, each doubling quadruples it, and walking a cell costs about three times a target of a plain
# pass. So the queries left once 96 (r/s)^2 reaches a frame's size compare every target of their frame instead
# (sqrt(n / NEAREST_EXHAUSTIVE_WORK) spacings, 40 for 150k points; on a GPU read once per warp, by broadcast).
NEAREST_EXHAUSTIVE_WORK = 96.0
# On a GPU a warp's 32 queries share each target read of the whole-frame comparison while the grid rounds' walks
# diverge, so the switch comes sooner there: at most this many spacings, which the rounds' doubling radii (1, 2,
# 4, 8, 16, 32 spacings) turn into "after the round at 16": queries over a scan's holes or past its border, which
# no round of a few spacings answers, go to the comparison, those up to 16 spacings off the surface stay in the
# grid (a comparison costs a frame's worth of distances a query, a round at 16 spacings a few hundred).
NEAREST_EXHAUSTIVE_SPACINGS_GPU = 24.0
# Few such queries leave a GPU idle: each is split over up to this many neighbouring threads (coalesced reads of
# its frame) while queries x lanes stay within NEAREST_EXHAUSTIVE_THREADS, about what fills one; many are one thread
# each, where a warp's 32 queries share every target read (a broadcast). Launches hold at most
# NEAREST_EXHAUSTIVE_SLOTS query-lanes.
NEAREST_EXHAUSTIVE_LANES = 64
NEAREST_EXHAUSTIVE_THREADS = 1 << 18
NEAREST_EXHAUSTIVE_SLOTS = 1 << 21
# Queries given in no particular order are sorted by their frame and the base-grid cell that holds them (at most
# NEAREST_ORDER_CELLS cells a side) before the search when there are at least NEAREST_ORDER_MIN: neighbouring
# threads then walk the same cells, which the CPU's cache and a GPU's warps reward; the answers do not change.
NEAREST_ORDER_MIN = 4096
NEAREST_ORDER_CELLS = 1024
# lanes a group's bounding box is reduced over on a GPU (group_bounds)
BOUNDS_LANES = 256


def spatial_order(points: np.ndarray, cell: float, *, frames: int = 1) -> np.ndarray:
    """(frames * n,) int32 order of points (n, 3) by the grid cell of side ``cell`` that holds them (rows of cells,
    then planes): queries taken in this order visit the same cells one after another, which the CPU's cache and the
    GPU's warps both reward; the answers do not depend on it. With frames > 1, the order of frames x n flattened
    queries that follow the same points into each frame: frame by frame, the points in that order.
    """
    c = np.floor(np.asarray(points, np.float64) / max(float(cell), 1e-30))
    c = np.nan_to_num(c - np.nanmin(c, axis=0) if len(c) else c, nan=0.0).astype(np.int64)
    key = (c[:, 2] * (c[:, 1].max(initial=0) + 1) + c[:, 1]) * (c[:, 0].max(initial=0) + 1) + c[:, 0]
    perm = np.argsort(key, kind="stable")
    return (np.arange(frames, dtype=np.int64)[:, None] * len(perm) + perm[None]).reshape(-1).astype(np.int32)


class PointIndex:
    """A hash grid over target points, optionally split into groups (frames).

    targets: (P, 3) float32 points, or a list of per-frame arrays (n_t, 3) that become groups 0..T-1, or (P, 3)
    already concatenated with ``group_offsets`` (T + 1,). ``offsets`` (T + 1,) gives each group's slice of the
    concatenated targets.
    """

    def __init__(self, targets, *, device: str, cell: float | None = None, dims: int = 128,
                 group_offsets: np.ndarray | None = None):
        if group_offsets is not None:
            pts = np.ascontiguousarray(targets, np.float32).reshape(-1, 3)
            self.offsets = np.asarray(group_offsets, np.int64)
            if self.offsets[-1] != len(pts):
                raise ValueError(f"PointIndex: group offsets end at {self.offsets[-1]} for {len(pts)} targets")
        elif isinstance(targets, (list, tuple)):
            counts = np.array([len(t) for t in targets], np.int64)
            pts = np.concatenate([np.asarray(t, np.float32).reshape(-1, 3) for t in targets]) if len(targets) else np.zeros((0, 3), np.float32)
            self.offsets = np.concatenate([[0], np.cumsum(counts)])
        else:
            pts = np.asarray(targets, np.float32).reshape(-1, 3)
            self.offsets = None
        if len(pts) == 0:
            raise ValueError("PointIndex needs at least one target point")
        self.device = device
        self.grouped = self.offsets is not None
        if not self.grouped:
            self.offsets = np.array([0, len(pts)])
        self.points_np = pts
        self.points = wp.array(pts, dtype=wp.vec3, device=device)
        self._group_offsets = wp.array(self.offsets.astype(np.int32), dtype=wp.int32, device=device)
        lo, hi, total, self._groups = self._bounds()
        counts = np.diff(self.offsets)
        filled = (counts > 0) & (lo <= hi).all(1)         # groups with a finite point
        if cell:
            self.cell = float(cell)
        else:
            spacings = [spacing_from_bounds(lo[g], hi[g], counts[g]) for g in np.flatnonzero(filled)]
            self.cell = 3.0 * float(np.median(spacings) if self.grouped else spacings[0])
        # the queries still unanswered when the search radius reaches this many point spacings compare every target
        # of their frame (see NEAREST_EXHAUSTIVE_WORK); None searches the grid to the end
        frame = float(np.mean(counts[filled]))
        self.exhaustive_spacings = float(np.sqrt(frame / NEAREST_EXHAUSTIVE_WORK))
        if wp.get_device(device).is_cuda:
            self.exhaustive_spacings = min(self.exhaustive_spacings, NEAREST_EXHAUSTIVE_SPACINGS_GPU)
        self.exhaustive_lanes = gpu_lanes(device, NEAREST_EXHAUSTIVE_LANES)
        self.span = NEAREST_SPAN_GPU if wp.get_device(device).is_cuda else NEAREST_SPAN
        self.lo, self.hi = lo[filled].min(0).astype(np.float32), hi[filled].max(0).astype(np.float32)     # (3,)
        self.diagonal = float(np.linalg.norm(self.hi - self.lo))
        self.centre = (total.sum(0) / len(pts)).astype(np.float32)      # (3,)
        self._dims = dims
        self._levels: dict[int, tuple[float, wp.HashGrid]] = {}
        # the nearest-point search's own copy of the targets, by group and cell, and its grids over it (made when
        # first needed): a cell's walk then reads consecutive targets instead of scattered ones
        self._sorted = None
        self._search: dict[tuple[int, bool], tuple] = {}
        self._no_normals = wp.empty(0, dtype=wp.vec3, device=device)   # nearest() without facing= reads none

    def _bounds(self):
        """Each group's bounding box lo, hi (G, 3) float32 and float64 sum (G, 3) of its finite points, and the
        group of every point (P,) int32 on the device (None for an ungrouped index), from one launch of
        ``group_bounds`` (BOUNDS_LANES lanes a group on a GPU), not from numpy passes over the (P, 3) array.
        """
        G = len(self.offsets) - 1
        lanes = gpu_lanes(self.device, BOUNDS_LANES)
        lo = wp.empty((G, lanes), dtype=wp.vec3, device=self.device)
        hi = wp.empty((G, lanes), dtype=wp.vec3, device=self.device)
        total = wp.empty((G, lanes), dtype=wp.vec3d, device=self.device)
        groups = wp.empty(self.points.shape[0] if self.grouped else 0, dtype=wp.int32, device=self.device)
        wp.launch(_k.group_bounds, dim=(G, lanes), inputs=[self.points, self._group_offsets],
                  outputs=[lo, hi, total, groups], device=self.device)
        return (lo.numpy().min(1), hi.numpy().max(1), total.numpy().sum(1),
                groups if self.grouped else None)

    @property
    def grid(self) -> wp.HashGrid:
        """The base hash grid over the targets (grouped as they are), for radius queries; made when first needed:
        the nearest-point search walks grids of its own (``_search_grids``).
        """
        return self._level(0)[1]

    def _level(self, k: int):
        """Grid k has cells 2^k times the base cell (made when first needed)."""
        if k not in self._levels:
            cell = self.cell * 2.0 ** k
            grid = wp.HashGrid(self._dims, self._dims, self._dims, device=self.device)
            if self._groups is not None:
                grid.build(self.points, cell, groups=self._groups)
            else:
                grid.build(self.points, cell)
            self._levels[k] = (cell, grid)
        return self._levels[k]

    def _sorted_targets(self):
        """(the targets' indices (P,) int32 in the search's order, the targets (P,) vec3 and their groups (P,) int32
        or None in that order): by group, then by base-grid cell, so each group is one slice (``offsets``) and a
        cell's targets lie side by side in memory.
        """
        if self._sorted is None:
            P, grouped = self.points.shape[0], self._groups is not None
            gw = self._groups if grouped else wp.full(P, -1, dtype=wp.int32, device=self.device)
            ids = wp.clone(self.query_order(self.points, gw))
            pts = wp.empty(P, dtype=wp.vec3, device=self.device)
            groups = wp.empty(P if grouped else 0, dtype=wp.int32, device=self.device)
            wp.launch(_k.gather_targets, dim=P, inputs=[self.points, gw if grouped else groups, ids],
                      outputs=[pts, groups], device=self.device)
            self._sorted = (ids, pts, groups if grouped else None)
        return self._sorted

    def _search_grids(self, k: int, per_group: bool):
        """Level k of the nearest-point search's grids, cells 2^k base cells wide: (cell_points (P,) int32,
        cell_start, cell_end (G * D^3,) int32, inv_cell, D) for nearest_within. One grid of D = dims cells a side
        over every sorted target, or with per_group one grid a group over its own targets (D = NEAREST_GROUP_DIMS),
        all of them built together: one key launch and one radix sort over every target, not a build a group.
        """
        key = (k, per_group)
        if key not in self._search:
            _, pts, groups = self._sorted_targets()
            P, dev = pts.shape[0], self.device
            per_group = per_group and groups is not None
            dims = min(self._dims, NEAREST_GROUP_DIMS) if per_group else self._dims
            G = len(self.offsets) - 1 if per_group else 1
            if G * dims ** 3 >= 2 ** 31 - 1:
                raise ValueError(f"PointIndex: {G} groups of {dims}^3 cells overflow the search grids' int32 keys")
            inv_cell = float(np.float32(1.0 / (self.cell * 2.0 ** k)))
            keys = wp.empty(2 * P, dtype=wp.int32, device=dev)
            values = wp.empty(2 * P, dtype=wp.int32, device=dev)
            no_groups = wp.empty(0, dtype=wp.int32, device=dev)
            wp.launch(_k.search_cell_keys, dim=P, inputs=[pts, groups if per_group else no_groups, inv_cell, dims, G],
                      outputs=[keys, values], device=dev)
            wp.utils.radix_sort_pairs(keys, values, P)
            start = wp.zeros(G * dims ** 3, dtype=wp.int32, device=dev)
            end = wp.zeros(G * dims ** 3, dtype=wp.int32, device=dev)
            wp.launch(_k.search_cell_ranges, dim=P, inputs=[keys, P], outputs=[start, end], device=dev)
            self._search[key] = (values[:P], start, end, inv_cell, dims)
        return self._search[key]

    def grid_for(self, radius: float) -> wp.HashGrid:
        """The grid whose cell best suits a radius query (sums over every point within ``radius``): cells 8^m times
        the base cell, the smallest with ``radius`` at most 4 cells, so a wide query never sweeps more than a few.
        """
        m = 0
        while radius > 4.0 * self.cell * 8.0 ** m:
            m += 1
        return self._level(3 * m)[1]

    def grid_at_least(self, width: float) -> wp.HashGrid:
        """The grid of the narrowest cells at least ``width`` wide (2^k times the base cell): a query that sums
        over every point within ``width`` then walks at most 3 x 3 x 3 cells, which costs less than the many
        smaller cells that would hold fewer points beyond the radius (the colour flow's reads).
        """
        k = 0
        while self.cell * 2.0 ** k < width:
            k += 1
        return self._level(k)[1]

    def nearest(self, queries, groups=None, *, radius: float | None = None, facing=None, order=None):
        """Distance to, and global index of, the nearest target of each query.

        queries: (Q, 3) numpy or a Warp vec3 array. groups: (Q,) int32 frame of each query (grouped index only).
        order: optional (Q,) int32 permutation the queries are taken in (``spatial_order``): speed only; without
        one, Q >= NEAREST_ORDER_MIN queries are taken in the order of their frame and grid cell (``query_order``).
        facing: optional (query_normals (Q, 3), target_normals (P, 3), min_cos): only targets whose unit normal
        is within acos(min_cos) of the query's count (ungrouped indexes only); a query with no such target anywhere
        gets index -1, as does a query that is not finite.
        Returns (dist (Q,) float32, index (Q,) int32) as Warp arrays. Exact: queries with nothing inside the
        search radius are retried with a doubled radius until the radius covers every target.
        """
        dev = self.device
        qn = tn = self._no_normals
        min_cos = -2.0
        if facing is not None:
            if groups is not None or self.grouped:
                raise ValueError("PointIndex.nearest: facing= needs an ungrouped index and no groups")
            qn = wp.array(np.ascontiguousarray(facing[0], np.float32).reshape(-1, 3), dtype=wp.vec3, device=dev)
            tn = wp.array(np.ascontiguousarray(facing[1], np.float32).reshape(-1, 3), dtype=wp.vec3, device=dev)
            min_cos = float(facing[2])
            if tn.shape[0] != self.points.shape[0]:
                raise ValueError(f"PointIndex.nearest: {tn.shape[0]} target normals for {self.points.shape[0]} targets")
        q = queries if isinstance(queries, wp.array) else wp.array(np.ascontiguousarray(queries, np.float32), dtype=wp.vec3, device=dev)
        n = q.shape[0]
        if groups is None:
            g = wp.full(n, -1, dtype=wp.int32, device=dev)
        else:
            g = groups if isinstance(groups, wp.array) else wp.array(np.ascontiguousarray(groups, np.int32), dtype=wp.int32, device=dev)
        dist = wp.empty(n, dtype=float, device=dev)
        index = wp.empty(n, dtype=wp.int32, device=dev)
        if order is None and n >= NEAREST_ORDER_MIN:
            order = self.query_order(q, g)
        if not isinstance(order, wp.array):
            order = np.arange(n, dtype=np.int32) if order is None else np.ascontiguousarray(order, np.int32)
            order = wp.array(order, dtype=wp.int32, device=dev)
        active = order
        # the nearest target each query has seen beyond its radius so far (see nearest_within)
        seen_d = wp.full(n, 1.0e38, dtype=float, device=dev)
        seen_i = wp.full(n, -1, dtype=wp.int32, device=dev)
        r = float(radius) if radius else NEAREST_FIRST_SPACINGS * self.cell / 3.0
        exhaustive = self.exhaustive_spacings
        ids, pts, _ = self._sorted_targets()
        # queries that name their group walk that group's own grid; without groups, every target's grid
        per_group = self.grouped and groups is not None
        while active.shape[0] > 0:
            if exhaustive is not None and r >= exhaustive * self.cell / 3.0:
                self._nearest_exhaustive(q, g, active, qn, tn, min_cos, facing is not None, r, dist, index)
                break
            level = max(int(np.ceil(np.log2(r / (self.span * self.cell)) - 1e-9)), 0)
            cell_points, cell_start, cell_end, inv_cell, dims = self._search_grids(level, per_group)

            def chunk(a, b, grid=(cell_points, cell_start, cell_end, inv_cell, dims), act=active, r=r):
                wp.launch(_k.nearest_within, dim=b - a,
                          inputs=[*grid, q, g, act[a:b], pts, r, qn, tn, min_cos, int(facing is not None),
                                  ids, seen_d, seen_i], outputs=[dist, index], device=dev)

            run_split(dev, active.shape[0], chunk, module=_k)
            active, far = self._unresolved(active, q, index)
            if active.shape[0] == 0:
                break
            if r > 2.0 * (self.diagonal + far) + 1.0:
                break   # nothing to find at all: an empty group
            r *= 2.0
        return dist, index

    def query_order(self, queries: wp.array, groups: wp.array) -> wp.array:
        """(Q,) int32 order of the queries (Q,) vec3 with their groups (Q,) int32 (-1: ungrouped) by group, then
        by the cell of a grid over the targets' bounding box that holds them (the base cell, or the box's longest
        side over NEAREST_ORDER_CELLS if coarser): one key launch and a radix sort on the device.
        """
        n, dev = queries.shape[0], self.device
        side = float(max((self.hi - self.lo).max(), 1e-30))
        cell = max(self.cell, side / NEAREST_ORDER_CELLS)
        cells = int(min(NEAREST_ORDER_CELLS, np.floor(side / cell) + 1))
        keys = wp.empty(2 * n, dtype=wp.int64, device=dev)
        values = wp.empty(2 * n, dtype=wp.int32, device=dev)
        wp.launch(_k.query_cell_keys, dim=n, inputs=[queries, groups, wp.vec3(*self.lo), 1.0 / cell, cells],
                  outputs=[keys, values], device=dev)
        groups_n = len(self.offsets) - 1
        end_bit = int(np.ceil(np.log2((groups_n + 1) * float(cells) ** 3 + 1)))
        wp.utils.radix_sort_pairs(keys, values, n, end_bit=min(end_bit, 63))
        return values[:n]

    def _unresolved(self, active: wp.array, q: wp.array, index: wp.array):
        """The finite queries of ``active`` that found no target, in their order (on the device), and their largest
        distance from the targets' centre; only two numbers come back to the host, in one copy (each copy back
        waits for the device, and a search takes several rounds).
        """
        dev, n = self.device, active.shape[0]
        flags = wp.empty(n, dtype=wp.int32, device=dev)
        far = wp.zeros(1, dtype=float, device=dev)
        wp.launch(_k.flag_unresolved, dim=n, inputs=[active, index, q, wp.vec3(*self.centre)], outputs=[flags, far],
                  device=dev)
        position = wp.empty(n, dtype=wp.int32, device=dev)
        wp.utils.array_scan(flags, position, inclusive=True)
        both = wp.empty(2, dtype=wp.float64, device=dev)
        wp.launch(_k.unresolved_summary, dim=1, inputs=[position, far], outputs=[both], device=dev)
        count, farthest = both.numpy()
        count = int(count)
        left = wp.empty(count, dtype=wp.int32, device=dev)
        if count:
            wp.launch(_k.compact_flagged, dim=n, inputs=[active, flags, position], outputs=[left], device=dev)
        return left, float(farthest)

    def _nearest_exhaustive(self, q, g, active, qn, tn, min_cos: float, facing: bool, r: float, dist, index):
        """Answer the queries ``active`` by comparing every target of their group (nearest_exhaustive over
        up to ``exhaustive_lanes`` lanes a query on a GPU, fewer when the queries fill it themselves, one on a CPU,
        split over its threads; then nearest_exhaustive_reduce), in slices that bound the lanes' buffer.
        """
        offsets = self._group_offsets
        lanes = max(1, min(int(self.exhaustive_lanes), NEAREST_EXHAUSTIVE_THREADS // max(active.shape[0], 1)))
        step = max(1, NEAREST_EXHAUSTIVE_SLOTS // lanes)
        n = active.shape[0]
        part_d = wp.empty((min(n, step), lanes), dtype=float, device=self.device)
        part_i = wp.empty((min(n, step), lanes), dtype=wp.int32, device=self.device)
        for a in range(0, n, step):
            b = min(a + step, n)

            def chunk(c0, c1, a=a):
                wp.launch(_k.nearest_exhaustive, dim=(c1 - c0, lanes),
                          inputs=[q, g, active[a + c0:a + c1], self.points, offsets, qn, tn, min_cos, int(facing)],
                          outputs=[part_d[c0:c1], part_i[c0:c1]], device=self.device)

            run_split(self.device, b - a, chunk, min_chunk=16, module=_k)
            wp.launch(_k.nearest_exhaustive_reduce, dim=b - a, inputs=[active[a:b], part_d, part_i, r],
                      outputs=[dist, index], device=self.device)

    def normals(self, radius: float | None = None, *, offsets: wp.array | None = None) -> wp.array:
        """Unit normals (P,) of the targets by neighbourhood PCA within radius (default 2.5 point spacings,
        about 20 neighbours: enough for a stable plane, few enough for 100k x 40 points).

        offsets: optional (P,) float array, filled in the same pass with ``plane_offsets`` of these normals.
        """
        r = float(radius) if radius else 2.5 * self.cell / 3.0
        out = wp.empty(self.points.shape[0], dtype=wp.vec3, device=self.device)
        off = offsets if offsets is not None else wp.empty(0, dtype=float, device=self.device)
        if offsets is not None and offsets.shape[0] != out.shape[0]:
            raise ValueError(f"offsets must have one entry per point ({out.shape[0]}), got {offsets.shape[0]}")
        gw = self._groups if self.grouped else wp.full(out.shape[0], -1, dtype=wp.int32, device=self.device)
        grid = self.grid        # made here, not by the threads of run_split

        def chunk(a, b):
            wp.launch(_k.estimate_normals, dim=b - a, inputs=[grid.id, self.points, gw, r, int(a)],
                      outputs=[out, off], device=self.device)

        run_split(self.device, out.shape[0], chunk, module=_k)
        return out

    def plane_offsets(self, normals: wp.array, radius: float | None = None) -> wp.array:
        """(P,) float offsets along the normals (P,) of the planes fitted to each target's neighbours within radius
        (default 2.5 point spacings, as for the normals): the targets' own noise along their normal.
        """
        r = float(radius) if radius else 2.5 * self.cell / 3.0
        out = wp.empty(self.points.shape[0], dtype=float, device=self.device)
        gw = self._groups if self.grouped else wp.full(out.shape[0], -1, dtype=wp.int32, device=self.device)
        grid = self.grid        # made here, not by the threads of run_split

        def chunk(a, b):
            wp.launch(_k.plane_offsets, dim=b - a, inputs=[grid.id, self.points, gw, normals, r, int(a)],
                      outputs=[out], device=self.device)

        run_split(self.device, out.shape[0], chunk, module=_k)
        return out

    def oriented_normals(self, seed: np.ndarray, *, motion: np.ndarray | None = None) -> np.ndarray:
        """(P, 3) float32 unit normals, oriented consistently over the surface (an ungrouped index).

        seed: (P, 3) a direction each normal should roughly face (e.g. away from the face's centre). motion: optional
        (T, P, 3) positions of the same points in other frames (a tracked sequence).

        The side is carried from point to point along a minimum spanning tree of the neighbours within 2.5 point
        spacings (Hoppe et al. 1992), whose edges cost more the less their normal lines agree and the more they
        run along a normal, across a gap, rather than along the surface. With motion, two points whose offset
        changes by more than half their distance (one spacing at least) are not neighbours: two sheets that touch
        in one frame (closed lips, a closed eye) part or slide in another, while one sheet's skin only stretches.
        Each piece of the tree (a part of the scan that no edge reaches) starts from the point whose normal agrees
        best with its seed, then takes the side that most of its normals' seeds agree with.
        """
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

        n = self.normals()
        P = self.points.shape[0]
        seed = np.asarray(seed, np.float64).reshape(P, 3)
        r = ORIENT_SPACINGS * self.cell / 3.0
        grid = self.grid_for(r)
        frames = 0 if motion is None else int(np.shape(motion)[0])
        mw = wp.array(np.ascontiguousarray(motion, np.float32).reshape(-1, 3) if frames else np.zeros((1, 3), np.float32),
                      dtype=wp.vec3, device=self.device)
        if frames and mw.shape[0] != frames * P:
            raise ValueError(f"PointIndex.oriented_normals: motion of shape {np.shape(motion)} for {P} points")
        args = [grid.id, self.points, n, r, mw, frames, ORIENT_MAX_STRAIN, self.cell / 3.0, ORIENT_ACROSS_WEIGHT]
        count = wp.empty(P, dtype=wp.int32, device=self.device)
        none_i, none_f = wp.empty(1, dtype=wp.int32, device=self.device), wp.empty(1, dtype=float, device=self.device)
        wp.launch(_k.surface_edges, dim=P, inputs=[*args, 0, none_i], outputs=[count, none_i, none_f],
                  device=self.device)
        c = count.numpy().astype(np.int64)
        start = np.concatenate([[0], np.cumsum(c)])
        E = int(start[-1])
        ej = wp.empty(max(E, 1), dtype=wp.int32, device=self.device)
        ew = wp.empty(max(E, 1), dtype=float, device=self.device)
        wp.launch(_k.surface_edges, dim=P, inputs=[*args, 1, wp.array(start[:-1].astype(np.int32), dtype=wp.int32,
                                                                      device=self.device)],
                  outputs=[count, ej, ew], device=self.device)
        nn = n.numpy().astype(np.float64)
        ei = np.repeat(np.arange(P), c)
        tree = minimum_spanning_tree(coo_matrix((ew.numpy()[:E].astype(np.float64), (ei, ej.numpy()[:E])),
                                                shape=(P, P)).tocsr())
        pieces, label = connected_components(tree, directed=False)
        # each piece's root: its point whose normal line agrees best with its seed; a virtual node P joins the
        # roots, so one breadth-first pass orders every piece
        agree = np.abs((nn * seed).sum(1)) / np.maximum(np.linalg.norm(seed, axis=1), 1e-30)
        by_piece = np.lexsort((-agree, label))
        roots = by_piece[np.concatenate([[0], np.flatnonzero(np.diff(label[by_piece])) + 1])]
        coo = tree.tocoo()
        rows = np.concatenate([coo.row, coo.col, np.full(pieces, P)])
        cols = np.concatenate([coo.col, coo.row, roots])
        forest = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(P + 1, P + 1)).tocsr()
        _, parent = breadth_first_order(forest, P, directed=True)
        parent = parent[:P]
        # each point's side relative to its parent, then the product along the path to its root by pointer
        # jumping (log depth numpy passes, no loop over points)
        up = np.where(parent == P, 0, parent)
        rel = np.where(parent == P, np.sign((nn * seed).sum(1)), np.sign((nn * nn[up]).sum(1)))
        rel = np.where(rel == 0, 1.0, rel)
        sign, anc = rel.copy(), parent.copy()
        while (anc < P).any():
            deep = anc < P
            sign[deep] *= sign[anc[deep]]
            anc[deep] = anc[anc[deep]]
        out = nn * sign[:, None]
        # each piece takes the side most of its normals' seeds agree with (a root can sit where the seed misleads)
        against = np.bincount(label, weights=((out * seed).sum(1) < 0).astype(np.float64), minlength=pieces)
        flip = against > 0.5 * np.bincount(label, minlength=pieces)
        out[flip[label]] *= -1.0
        return out.astype(np.float32)

    def point_to_plane(self, queries, index, target_normals) -> wp.array:
        """|(q - t) . n_t| for each query and its nearest target t (from ``nearest``)."""
        q = queries if isinstance(queries, wp.array) else wp.array(np.ascontiguousarray(queries, np.float32), dtype=wp.vec3, device=self.device)
        out = wp.zeros(q.shape[0], dtype=float, device=self.device)
        wp.launch(_k.point_to_plane, dim=q.shape[0], inputs=[q, index, self.points, target_normals], outputs=[out],
                  device=self.device)
        return out


def nearest(queries: np.ndarray, targets: np.ndarray, *, device: str = "cpu"):
    """Nearest target of each query: (dist (Q,) float32, index (Q,) int64) as numpy arrays."""
    idx = PointIndex(targets, device=device)
    d, i = idx.nearest(queries)
    return d.numpy(), i.numpy().astype(np.int64)


class FrameIndex:
    """Every frame's scan, indexed in chunks of consecutive frames so that a long capture never sits on the device
    whole: each chunk is a grouped :class:`PointIndex` built when needed (only one is kept when streaming).

    scans: T arrays (n_t, 3) float32. frames_per_chunk: None keeps all frames in one resident chunk.
    colours: T arrays (n_t,) float32, each point's luminance, or None (``colours_np``, over the concatenation).
    Global point indices run over the concatenation of the scans (``points_np``, ``offsets`` (T + 1,)).
    """

    def __init__(self, scans, *, device: str, frames_per_chunk: int | None = None, colours: list | None = None):
        self.scans = [np.ascontiguousarray(s, np.float32).reshape(-1, 3) for s in scans]
        self.T = len(self.scans)
        self.device = device
        counts = np.array([len(s) for s in self.scans], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(counts)])
        self.points_np = np.concatenate(self.scans) if self.T else np.zeros((0, 3), np.float32)
        self.colours_np = None if colours is None else \
            np.concatenate([np.asarray(c, np.float32).ravel() for c in colours])
        self._colours: wp.array | None = None
        self.chunk = int(frames_per_chunk) if frames_per_chunk else max(self.T, 1)
        self._cell: float | None = None
        self._resident: dict[int, PointIndex] = {}
        self._resident_normals: dict = {}
        self._normals: np.ndarray | None = None
        self._offsets: np.ndarray | None = None     # streaming: the fitted planes' offsets beside the normals

    @property
    def cell(self) -> float:
        """The hash grids' base cell, stage units: 3 x the median over the frames of each scan's spacing
        (:func:`warpface.geometry.surface_spacing`). With every frame resident it is the resident index's own, from
        the bounds it reduces on the device; streaming, every chunk shares the one from the host's bounds.
        """
        if self._cell is None:
            if self.streaming:
                self._cell = 3.0 * float(np.median([surface_spacing(s) for s in self.scans if len(s)]))
            else:
                self._cell = self.index(0).cell
        return self._cell

    @property
    def streaming(self) -> bool:
        """Whether only one chunk of frames is on the device at a time."""
        return self.chunk < self.T

    def ranges(self):
        """The chunks as (first frame, end frame) pairs."""
        return [(a, min(a + self.chunk, self.T)) for a in range(0, self.T, self.chunk)]

    def index(self, a: int) -> PointIndex:
        """The grouped index of the chunk starting at frame ``a`` (groups are frames a.. as 0..)."""
        if a not in self._resident:
            if self.streaming:
                self._resident.clear()           # one chunk on the device at a time
            b = min(a + self.chunk, self.T)
            if a == 0 and b == self.T:      # every frame: the concatenation is made already
                self._resident[a] = PointIndex(self.points_np, device=self.device, group_offsets=self.offsets)
            else:
                self._resident[a] = PointIndex(self.scans[a:b], device=self.device, cell=self.cell)
        return self._resident[a]

    def normals_np(self) -> np.ndarray:
        """(P, 3) float32 unit normals of every scan point (PCA of its neighbourhood), computed chunk by chunk
        (streaming, with their fitted planes' offsets, kept on the host beside them).
        """
        if self._normals is None:
            if not self.streaming and self.T:
                self._normals = self.chunk_normals(0).numpy()
            else:
                normals, offsets = [], []
                for a, _ in self.ranges():
                    idx = self.index(a)
                    off = wp.empty(idx.points.shape[0], dtype=float, device=self.device)
                    normals.append(idx.normals(offsets=off).numpy())
                    offsets.append(off.numpy())
                self._normals = np.concatenate(normals) if normals else np.zeros((0, 3), np.float32)
                self._offsets = np.concatenate(offsets) if offsets else np.zeros(0, np.float32)
        return self._normals

    def chunk_normals(self, a: int) -> wp.array:
        """The normals of the chunk starting at frame ``a``, on the device (kept while the chunk is resident).
        Streaming, each chunk's come from the host copy (``normals_np``), not from the PCA again.
        """
        key = ("normals", a)
        if key not in self._resident_normals:
            if self.streaming:
                self._resident_normals.clear()
                b = min(a + self.chunk, self.T)
                self._resident_normals[key] = wp.array(self.normals_np()[self.offsets[a]:self.offsets[b]],
                                                       dtype=wp.vec3, device=self.device)
            else:
                # the fitted planes' offsets come from the same neighbourhoods: one pass for both
                idx = self.index(a)
                offsets = wp.empty(idx.points.shape[0], dtype=float, device=self.device)
                self._resident_normals[key] = idx.normals(offsets=offsets)
                self._resident_normals[("offsets", a)] = offsets
        return self._resident_normals[key]

    def chunk_plane_offsets(self, a: int) -> wp.array:
        """The plane offsets (``PointIndex.plane_offsets``) of the chunk starting at frame ``a`` along its normals,
        on the device, kept while the chunk is resident (each chunk's index finds the same neighbours).
        """
        key = ("offsets", a)
        if key not in self._resident_normals:
            # resident, the normals' pass made them; streaming, a new chunk's normals drop the last chunk's
            # offsets, and the host copy made beside the normals has them
            self.chunk_normals(a)
            if key not in self._resident_normals:
                b = min(a + self.chunk, self.T)
                self._resident_normals[key] = wp.array(self._offsets[self.offsets[a]:self.offsets[b]], dtype=float,
                                                       device=self.device)
        return self._resident_normals[key]

    def nearest(self, queries: np.ndarray, groups: np.ndarray, order: np.ndarray | None = None):
        """Nearest scan point of each query (Q, 3) in its frame ``groups`` (Q,): (dist (Q,) float32, global index
        (Q,) int64), numpy. order: optional (Q,) permutation to take the queries in (speed only; used when every
        frame is resident).
        """
        q = np.ascontiguousarray(queries, np.float32).reshape(-1, 3)
        g = np.asarray(groups, np.int64)
        dist = np.zeros(len(q), np.float32)
        idx = np.zeros(len(q), np.int64)
        for a, b in self.ranges():
            sel = np.flatnonzero((g >= a) & (g < b))
            if len(sel) == 0:
                continue
            whole = len(sel) == len(q)
            d, i = self.index(a).nearest(q[sel], (g[sel] - a).astype(np.int32), order=order if whole else None)
            dist[sel] = d.numpy()
            idx[sel] = i.numpy().astype(np.int64) + self.offsets[a]
        return dist, idx

    def _resident_colours(self) -> wp.array:
        """Every frame's colours on the device, uploaded once (every frame resident)."""
        if self._colours is None:
            self._colours = wp.array(self.colours_np, dtype=float, device=self.device)
        return self._colours

    def frame_colours(self, t: int) -> wp.array:
        """Frame t's colours (n_t,) float32 on the device (the FrameIndex must have colours)."""
        if not self.streaming:
            return self._resident_colours()[int(self.offsets[t]): int(self.offsets[t + 1])]
        return wp.array(self.colours_np[self.offsets[t]: self.offsets[t + 1]], dtype=float, device=self.device)

    def chunk_colours(self, a: int) -> wp.array:
        """The colours (n,) float32 of the chunk starting at frame ``a`` on the device, beside its index's points
        (the FrameIndex must have colours).
        """
        b = min(a + self.chunk, self.T)
        if not self.streaming:
            return self._resident_colours()
        return wp.array(self.colours_np[self.offsets[a]: self.offsets[b]], dtype=float, device=self.device)

    def gather_points(self, centres: np.ndarray, groups: np.ndarray, radius: float, cap: int, gather_fn):
        """The points ``gather`` picks, on the device: (points (X,) vec3, index (U,) int32 into them, start (P + 1,)
        int64, colours (X,) float32 beside the points or None), centre p's being points[index[start[p]:start[p +
        1]]]. With every frame resident, points is the index's own and nothing comes to the host but the counts.
        """
        g = np.asarray(groups, np.int64)
        if not self.streaming:
            idx, start, _ = gather_fn(self.index(0), centres, g, radius, cap, on_device=True)
            col = None if self.colours_np is None else self._resident_colours()
            return self.index(0).points, idx, np.asarray(start, np.int64), col
        idx, start, _ = self.gather(centres, g, radius, cap, gather_fn)
        pts = wp.array(self.points_np[idx] if len(idx) else np.zeros((1, 3), np.float32), dtype=wp.vec3,
                       device=self.device)
        col = None if self.colours_np is None else \
            wp.array(self.colours_np[idx] if len(idx) else np.zeros(1, np.float32), dtype=float, device=self.device)
        return pts, wp.array(np.arange(len(idx), dtype=np.int32), dtype=wp.int32, device=self.device), start, col

    def gather(self, centres: np.ndarray, groups: np.ndarray, radius: float, cap: int, gather_fn):
        """``gather_fn(index, centres, local_groups, radius, cap) -> (idx, start, take)`` chunk by chunk, with the
        results put back in the order of ``centres`` and made global.
        """
        g = np.asarray(groups, np.int64)
        if not self.streaming:      # one chunk holding every frame: its indices are already global
            idx, start, take = gather_fn(self.index(0), centres, g, radius, cap)
            return idx.astype(np.int64), start.astype(np.int64), take
        lists = [None] * len(centres)
        for a, b in self.ranges():
            sel = np.flatnonzero((g >= a) & (g < b))
            if len(sel) == 0:
                continue
            idx, start, _ = gather_fn(self.index(a), centres[sel], g[sel] - a, radius, cap)
            for k, s in enumerate(sel):
                lists[s] = idx[start[k]:start[k + 1]].astype(np.int64) + self.offsets[a]
        lists = [x if x is not None else np.zeros(0, np.int64) for x in lists]
        take = np.array([len(x) for x in lists], np.int64)
        start = np.concatenate([[0], np.cumsum(take)]).astype(np.int64)
        return (np.concatenate(lists) if len(lists) else np.zeros(0, np.int64)), start, take
