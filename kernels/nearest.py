"""Hash-grid neighbourhood queries: nearest point, radius sums, normal estimation and orientation, temporal
correlation.

All grids may be grouped: ``group`` selects one frame's points of a grid built over several frames.
A negative group queries every point of the grid.
"""
import warp as wp

# forward code only: warpface differentiates nothing through these kernels, and without the adjoints each module
# compiles in about half the time and loads a smaller binary
wp.set_module_options({"enable_backward": False})


@wp.func
def _query(grid: wp.uint64, p: wp.vec3, radius: float, group: int):
    if group >= 0:
        return wp.hash_grid_query(grid, p, radius, group)
    return wp.hash_grid_query(grid, p, radius)


@wp.func
def _query_normal(query_normals: wp.array(dtype=wp.vec3), q: int, facing: int):
    """Query q's normal where the facing test is on (facing != 0), else a zero vector (no normals read)."""
    n = wp.vec3(0.0)
    if facing != 0:
        n = query_normals[q]
    return n


@wp.func
def _faces(target_normals: wp.array(dtype=wp.vec3), j: int, nq: wp.vec3, min_cos: float, facing: int):
    """Whether target j counts for a query of normal nq: always without the facing test, else when its normal is
    within acos(min_cos) of nq.
    """
    ok = True
    if facing != 0:     # nested, not `or`: an unused (empty) normal array must not be read
        if wp.dot(target_normals[j], nq) < min_cos:
            ok = False
    return ok


@wp.func
def _cell(x: float, inv_cell: float):
    """The cell coordinate of x on a line of cells 1 / inv_cell wide (clamped far beyond any grid)."""
    return int(wp.clamp(wp.floor(x * inv_cell), -1.0e9, 1.0e9))


@wp.func
def _wrap(c: int, dims: int):
    """The cell coordinate c modulo dims, in [0, dims)."""
    return ((c % dims) + dims) % dims


@wp.kernel
def search_cell_keys(
    points: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    inv_cell: float,
    dims: int,
    grids: int,
    keys: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.int32),
):
    """Launch dim (P,): keys[i] = the slot of point i in a stack of ``grids`` hash grids of dims^3 cells 1 / inv_cell
    wide (group g's grid from g * dims^3 on; with an empty ``groups`` every point in grid 0; cells wrap modulo
    dims), or grids * dims^3 for a point that is not finite (it sorts last and no cell holds it); values[i] = i:
    the pairs a radix sort turns into cell order.
    """
    i = wp.tid()
    p = points[i]
    cells = dims * dims * dims
    key = grids * cells
    if wp.isfinite(p):
        g = int(0)
        if groups.shape[0] > 0:
            g = groups[i]
        x = _wrap(_cell(p[0], inv_cell), dims)
        y = _wrap(_cell(p[1], inv_cell), dims)
        z = _wrap(_cell(p[2], inv_cell), dims)
        key = g * cells + (z * dims + y) * dims + x
    keys[i] = key
    values[i] = i


@wp.kernel
def search_cell_ranges(
    keys: wp.array(dtype=wp.int32),
    count: int,
    cell_start: wp.array(dtype=wp.int32),
    cell_end: wp.array(dtype=wp.int32),
):
    """Launch dim (count,): over the sorted keys (count,), cell_start[c] and cell_end[c] bound the run of key c
    (cell_start, cell_end zeroed before; a key past their end, a point that is not finite, has none).
    """
    i = wp.tid()
    k = keys[i]
    if k < cell_start.shape[0]:
        if i == 0 or keys[i - 1] != k:
            cell_start[k] = i
        if i == count - 1 or keys[i + 1] != k:
            cell_end[k] = i + 1


@wp.kernel
def nearest_within(
    cell_points: wp.array(dtype=wp.int32),
    cell_start: wp.array(dtype=wp.int32),
    cell_end: wp.array(dtype=wp.int32),
    inv_cell: float,
    dims: int,
    queries: wp.array(dtype=wp.vec3),
    query_group: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    targets: wp.array(dtype=wp.vec3),
    radius: float,
    query_normals: wp.array(dtype=wp.vec3),
    target_normals: wp.array(dtype=wp.vec3),
    min_cos: float,
    facing: int,
    target_ids: wp.array(dtype=wp.int32),
    seen_dist: wp.array(dtype=float),
    seen_index: wp.array(dtype=wp.int32),
    out_dist: wp.array(dtype=float),
    out_index: wp.array(dtype=wp.int32),
):
    """Launch dim (A,): for query ``q = active[a]``, the nearest target within ``radius``.

    The grids (``search_cell_keys``): G = cell_start.shape[0] / dims^3 hash grids of dims^3 cells 1 / inv_cell
    wide, cell c's targets being targets[cell_points[cell_start[c]:cell_end[c]]]. With one grid, it holds every
    target and a query searches all of them; with G > 1, grid g holds group g's targets alone, so a query walks only
    its frame's points (a query of no such group, or of an empty one, finds nothing here: the whole-frame
    comparison answers it).

    With ``facing`` != 0, only targets whose normal is within acos(min_cos) of the query's count (normals (Q,) and
    (P,)); that keeps a match from crossing to a facing surface, the lower lip for the upper. Otherwise the normal
    arrays are not read (pass empty ones).
    targets (P,) are in the search's order (by group and base cell), so a cell's walk reads nearby memory;
    target_ids (P,) gives each one's index in the caller's order, which the answers use (and a tie goes to the
    lower of them).
    seen_dist, seen_index (Q,): the squared distance and (search-order) index of the nearest target an earlier
    round of this query saw beyond its radius (a grid cell reaches past the radius; 1e38 and -1 before any). A
    target that near exists, so the search needs to look no farther: the radius shrinks to it and the answer is
    then certain.
    Writes out_index[q] = -1 where no target lies within the radius, with the nearest one seen beyond it in
    seen_dist, seen_index; the caller retries those with a larger radius. The answer is exact whenever it is
    found, since every target within the radius is visited.
    """
    a = wp.tid()
    q = active[a]
    p = queries[q]
    nq = _query_normal(query_normals, q, facing)
    # squared distances: one square root per query, not per target visited
    best = seen_dist[q]
    best_i = seen_index[q]
    reach = radius * radius
    if best <= reach:
        reach = best
    cells = dims * dims * dims
    grids = cell_start.shape[0] // cells
    base = int(0)
    walk = wp.isfinite(p)
    if grids > 1:
        group = query_group[q]
        if group < 0 or group >= grids:
            walk = False
        else:
            base = group * cells
    best_id = int(-1)
    if best_i >= 0:
        best_id = target_ids[best_i]
    if walk:
        # widened by a float32 rounding or two, so the box holds every target that ties with the one seen
        r = wp.sqrt(reach) * 1.000001
        x0 = _cell(p[0] - r, inv_cell)
        y0 = _cell(p[1] - r, inv_cell)
        z0 = _cell(p[2] - r, inv_cell)
        # a box wider than the grid would visit a wrapped cell twice
        x1 = wp.min(_cell(p[0] + r, inv_cell), x0 + dims - 1)
        y1 = wp.min(_cell(p[1] + r, inv_cell), y0 + dims - 1)
        z1 = wp.min(_cell(p[2] + r, inv_cell), z0 + dims - 1)
        for z in range(z0, z1 + 1):
            zc = base + _wrap(z, dims) * dims * dims
            for y in range(y0, y1 + 1):
                yc = zc + _wrap(y, dims) * dims
                for x in range(x0, x1 + 1):
                    c = yc + _wrap(x, dims)
                    for s in range(cell_start[c], cell_end[c]):
                        k = cell_points[s]
                        d = wp.length_sq(targets[k] - p)
                        if d <= best:
                            jid = target_ids[k]
                            if _faces(target_normals, jid, nq, min_cos, facing):
                                if d < best or best_id < 0 or jid < best_id:
                                    best = d
                                    best_i = k
                                    best_id = jid
    if best_i >= 0 and best <= reach:
        out_dist[q] = wp.sqrt(best)
        out_index[q] = best_id
    else:
        seen_dist[q] = best
        seen_index[q] = best_i
        out_dist[q] = radius
        out_index[q] = -1


@wp.kernel
def nearest_exhaustive(
    queries: wp.array(dtype=wp.vec3),
    query_group: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    targets: wp.array(dtype=wp.vec3),
    group_offsets: wp.array(dtype=wp.int32),
    query_normals: wp.array(dtype=wp.vec3),
    target_normals: wp.array(dtype=wp.vec3),
    min_cos: float,
    facing: int,
    part_dist: wp.array2d(dtype=float),
    part_index: wp.array2d(dtype=wp.int32),
):
    """Launch dim (A, L): lane l of query ``q = active[a]`` compares every L-th target of its group, from the l-th.

    group_offsets (G + 1,): each group's slice of ``targets`` (a negative group compares all targets). Writes the
    lane's nearest (squared distance, index; the lower index on a tie; -1 for none) to part_dist, part_index
    (A, L), which ``nearest_exhaustive_reduce`` combines. The L lanes of a query are neighbouring threads, so a
    warp reads consecutive targets: one coalesced load instead of a thread walking the whole frame alone.
    """
    a, lane = wp.tid()
    q = active[a]
    p = queries[q]
    nq = _query_normal(query_normals, q, facing)
    g = query_group[q]
    lo = int(0)
    hi = targets.shape[0]
    if g >= 0:
        lo = group_offsets[g]
        hi = group_offsets[g + 1]
    best = float(1.0e38)
    best_i = int(-1)
    for j in range(lo + lane, hi, part_dist.shape[1]):
        if not _faces(target_normals, j, nq, min_cos, facing):
            continue
        d = wp.length_sq(targets[j] - p)
        if d < best:
            best = d
            best_i = j
    part_dist[a, lane] = best
    part_index[a, lane] = best_i


@wp.kernel
def nearest_exhaustive_reduce(
    active: wp.array(dtype=wp.int32),
    part_dist: wp.array2d(dtype=float),
    part_index: wp.array2d(dtype=wp.int32),
    missing: float,
    out_dist: wp.array(dtype=float),
    out_index: wp.array(dtype=wp.int32),
):
    """Launch dim (A,): the nearest of query ``active[a]``'s lanes (the lower index on a tie): the answer of one
    pass over its group in index order, and of ``nearest_within`` with any radius that reaches it. A query with no
    target gets index -1 and distance ``missing``.
    """
    a = wp.tid()
    best = float(1.0e38)
    best_i = int(-1)
    for lane in range(part_dist.shape[1]):
        j = part_index[a, lane]
        if j >= 0:
            d = part_dist[a, lane]
            if d < best or (d == best and j < best_i):
                best = d
                best_i = j
    q = active[a]
    if best_i < 0:
        out_dist[q] = missing
    else:
        out_dist[q] = wp.sqrt(best)
    out_index[q] = best_i


@wp.kernel
def query_cell_keys(
    queries: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    lo: wp.vec3,
    inv_cell: float,
    cells: int,
    keys: wp.array(dtype=wp.int64),
    values: wp.array(dtype=wp.int32),
):
    """Launch dim (Q,): keys[q] = the query's group, then the plane, row and column of the cells x cells x cells
    grid of cells 1 / inv_cell wide from ``lo`` that holds it (clamped to the grid; a negative group counts as 0, a
    query that is not finite sorts after its group's cells), and values[q] = q: the pairs a radix sort turns into a spatial order.
    """
    q = wp.tid()
    p = queries[q]
    n = wp.int64(cells)
    key = (wp.int64(wp.max(groups[q], 0)) + wp.int64(1)) * n * n * n
    if wp.isfinite(p):
        c = (p - lo) * inv_cell
        x = wp.int64(wp.clamp(int(wp.floor(c[0])), 0, cells - 1))
        y = wp.int64(wp.clamp(int(wp.floor(c[1])), 0, cells - 1))
        z = wp.int64(wp.clamp(int(wp.floor(c[2])), 0, cells - 1))
        key = ((wp.int64(wp.max(groups[q], 0)) * n + z) * n + y) * n + x
    keys[q] = key
    values[q] = q


@wp.kernel
def flag_unresolved(
    active: wp.array(dtype=wp.int32),
    index: wp.array(dtype=wp.int32),
    queries: wp.array(dtype=wp.vec3),
    centre: wp.vec3,
    flags: wp.array(dtype=wp.int32),
    farthest: wp.array(dtype=float),
):
    """Launch dim (A,): flags[a] = 1 where query ``active[a]`` found no target and is finite (a NaN or infinite
    query has no nearest point), else 0; farthest[0] = the largest distance of a flagged query from ``centre``
    (a maximum, so the same whatever the order of the atomics).
    """
    a = wp.tid()
    q = active[a]
    p = queries[q]
    f = int(0)
    if index[q] < 0 and wp.isfinite(p):
        f = 1
        wp.atomic_max(farthest, 0, wp.length(p - centre))
    flags[a] = f


@wp.kernel
def unresolved_summary(
    position: wp.array(dtype=wp.int32),
    farthest: wp.array(dtype=float),
    out: wp.array(dtype=wp.float64),
):
    """Launch dim (1,): out = (the flagged count, the inclusive scan's last entry; farthest[0]): the two numbers a
    search round needs on the host, in one array so that one copy brings both back (float64 holds any count
    exactly).
    """
    out[0] = wp.float64(position[position.shape[0] - 1])
    out[1] = wp.float64(farthest[0])


@wp.kernel
def compact_flagged(
    active: wp.array(dtype=wp.int32),
    flags: wp.array(dtype=wp.int32),
    position: wp.array(dtype=wp.int32),
    out: wp.array(dtype=wp.int32),
):
    """Launch dim (A,): the flagged entries of ``active`` in their order; position is the inclusive scan of flags."""
    a = wp.tid()
    if flags[a] != 0:
        out[position[a] - 1] = active[a]


@wp.kernel
def point_to_plane(
    queries: wp.array(dtype=wp.vec3),
    nearest: wp.array(dtype=wp.int32),
    targets: wp.array(dtype=wp.vec3),
    target_normals: wp.array(dtype=wp.vec3),
    out_dist: wp.array(dtype=float),
):
    """Launch dim (Q,): |(q - t) . n_t| for each query's nearest target t."""
    i = wp.tid()
    j = nearest[i]
    if j >= 0:
        out_dist[i] = wp.abs(wp.dot(queries[i] - targets[j], target_normals[j]))


@wp.kernel
def estimate_normals(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    point_group: wp.array(dtype=wp.int32),
    radius: float,
    first: int,
    out_normals: wp.array(dtype=wp.vec3),
    out_offsets: wp.array(dtype=float),
):
    """Launch dim (n,): unit normal of the points first .. first + n - 1 in the grid's cell order from the PCA of
    their neighbours within radius (the eigenvector of the smallest covariance eigenvalue). Sign is arbitrary.
    Taking the points in the grid's order (built over ``points``) lets neighbouring threads read the same cells.
    out_offsets: where it has one entry per point, also the fitted plane's offset along that normal
    (:func:`plane_offsets`, the same float from the same neighbours); empty, none.
    """
    i = wp.hash_grid_point_id(grid, first + wp.tid())
    p = points[i]
    query = _query(grid, p, radius, point_group[i])
    j = int(0)
    n = float(0.0)
    s = wp.vec3(0.0)
    c = wp.mat33(0.0)
    while wp.hash_grid_query_next(query, j):
        d = points[j] - p
        if wp.length(d) <= radius:
            n += 1.0
            s += d
            c += wp.outer(d, d)
    nrm = wp.vec3(0.0, 0.0, 1.0)
    off = float(0.0)
    if n >= 3.0:
        mean = s / n
        cov = c / n - wp.outer(mean, mean)
        Q, ev = wp.eig3(cov)
        k = int(0)
        if ev[1] < ev[k]:
            k = 1
        if ev[2] < ev[k]:
            k = 2
        nrm = wp.normalize(wp.vec3(Q[0, k], Q[1, k], Q[2, k]))
        off = wp.dot(mean, nrm)
    out_normals[i] = nrm
    if out_offsets.shape[0] == points.shape[0]:
        out_offsets[i] = off


@wp.kernel
def neighbourhood_stats(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    values: wp.array(dtype=float),
    queries: wp.array(dtype=wp.int32),
    radius: float,
    out_sum: wp.array(dtype=float),
    out_max_other: wp.array(dtype=float),
    out_count: wp.array(dtype=wp.int32),
):
    """Launch dim (C,): for query point ``points[queries[c]]``, the sum of ``values`` over the points within
    radius, the largest value among those other than itself, and their count. points, values (N,).
    """
    c = wp.tid()
    i = queries[c]
    p = points[i]
    query = wp.hash_grid_query(grid, p, radius)
    j = int(0)
    s = float(0.0)
    m = float(-1.0e30)
    k = int(0)
    while wp.hash_grid_query_next(query, j):
        if wp.length(points[j] - p) <= radius:
            s += values[j]
            k += 1
            if j != i:
                m = wp.max(m, values[j])
    out_sum[c] = s
    out_max_other[c] = m
    out_count[c] = k


@wp.kernel
def frames_mean(
    values: wp.array2d(dtype=float),
    frames: wp.array(dtype=wp.int32),
    out: wp.array(dtype=float),
):
    """Launch dim (N,): point i's mean over the given frames of values (T, N), frames (T',), summed in float32 in
    frame order and divided by T' (numpy's ``values[frames].mean(0)``, the same floats): out (N,).
    """
    i = wp.tid()
    n = frames.shape[0]
    s = float(0.0)
    for t in range(n):
        s += values[frames[t], i]
    out[i] = s / float(n)


@wp.kernel
def standardise_series(
    values: wp.array2d(dtype=float),
    frames: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=float),
):
    """Launch dim (N,): point i's series over the given frames, values[frames[t], i] (values (T, N), frames (T',)),
    less its mean and divided by its norm (at least 1e-12), in float64 summed over t in order: out (N, T').
    """
    i = wp.tid()
    n = frames.shape[0]
    s = wp.float64(0.0)
    for t in range(n):
        s += wp.float64(values[frames[t], i])
    mean = s / wp.float64(n)
    ss = wp.float64(0.0)
    for t in range(n):
        x = wp.float64(values[frames[t], i]) - mean
        ss += x * x
    norm = wp.max(wp.sqrt(ss), wp.float64(1.0e-12))
    for t in range(n):
        out[i, t] = float((wp.float64(values[frames[t], i]) - mean) / norm)


@wp.kernel
def neighbourhood_correlation(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    series: wp.array2d(dtype=float),
    queries: wp.array(dtype=wp.int32),
    radius: float,
    out_sum: wp.array2d(dtype=float),
    out_count: wp.array2d(dtype=float),
):
    """Launch dim (C, L): the Pearson correlations between the (standardised) time series of query point
    ``queries[c]`` and those of its neighbours within radius, summed (out_sum (C, L)) and counted (out_count), lane
    l taking every L-th point the grid query visits; the caller's sum over lanes over their count is the mean.
    series (N, T), each row zero-mean unit-norm. The lanes of a query walk its cells together (shared reads).
    """
    c, lane = wp.tid()
    i = queries[c]
    p = points[i]
    T = series.shape[1]
    lanes = out_sum.shape[1]
    query = wp.hash_grid_query(grid, p, radius)
    j = int(0)
    acc = float(0.0)
    k = float(0.0)
    more = int(1)
    while more == 1:
        # a round: every lane steps over the next ``lanes`` candidates and keeps its own, then all work at once
        # (work inside the walk would run one lane at a time; the round is written out here as in
        # kernels/gmm.py's walks, since a Warp function cannot advance its caller's query)
        mine = int(-1)
        for s in range(lanes):
            if wp.hash_grid_query_next(query, j):
                if s == lane:
                    mine = j
            else:
                more = 0
                break
        if mine >= 0:
            if mine != i and wp.length(points[mine] - p) <= radius:
                dot = float(0.0)
                for t in range(T):
                    dot += series[i, t] * series[mine, t]
                acc += dot
                k += 1.0
    out_sum[c, lane] = acc
    out_count[c, lane] = k


@wp.kernel
def plane_offsets(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    point_group: wp.array(dtype=wp.int32),
    normals: wp.array(dtype=wp.vec3),
    radius: float,
    first: int,
    out_offsets: wp.array(dtype=float),
):
    """Launch dim (n,): the mean offset along its normal of the neighbours within radius of each point first ..
    first + n - 1 in the grid's cell order: the fitted plane's distance from the point (its sensor noise). The
    neighbours' mean is summed as :func:`estimate_normals` sums it, so for its normals the two give the same float.
    """
    i = wp.hash_grid_point_id(grid, first + wp.tid())
    p = points[i]
    nrm = normals[i]
    query = _query(grid, p, radius, point_group[i])
    j = int(0)
    n = float(0.0)
    s = wp.vec3(0.0)
    while wp.hash_grid_query_next(query, j):
        d = points[j] - p
        if wp.length(d) <= radius:
            n += 1.0
            s += d
    off = float(0.0)
    if n >= 3.0:
        off = wp.dot(s / n, nrm)
    out_offsets[i] = off


@wp.kernel
def project_to_plane(
    queries: wp.array(dtype=wp.vec3),
    nearest: wp.array(dtype=wp.int32),
    targets: wp.array(dtype=wp.vec3),
    target_normals: wp.array(dtype=wp.vec3),
    target_offsets: wp.array(dtype=float),
    max_step: float,
    out: wp.array(dtype=wp.vec3),
):
    """Launch dim (Q,): move each query along its nearest target's normal onto that target's fitted plane (through
    the target moved by target_offsets along its normal; none given: the target's own tangent plane), by at most
    max_step (a larger gap is an occlusion or a hole, not surface noise).
    """
    i = wp.tid()
    q = queries[i]
    j = nearest[i]
    if j >= 0:
        n = target_normals[j]
        d = wp.dot(q - targets[j], n)
        if target_offsets.shape[0] > 0:
            d = d - target_offsets[j]
        if wp.abs(d) <= max_step:
            q = q - d * n
    out[i] = q


@wp.func
def _stays_near(motion: wp.array(dtype=wp.vec3), frames: int, count: int, i: int, j: int, d0: wp.vec3,
                max_strain: float, floor: float):
    # the offset between two points of one sheet changes only by the skin's strain; across two sheets that touch
    # (closed lips, a closed eye) it changes as soon as they part or slide, by much more than their distance
    limit = max_strain * wp.max(wp.length(d0), floor)
    for t in range(frames):
        d = motion[t * count + j] - motion[t * count + i]
        if wp.length(d - d0) > limit:
            return False
    return True


@wp.kernel
def surface_edges(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    radius: float,
    motion: wp.array(dtype=wp.vec3),
    frames: int,
    max_strain: float,
    floor: float,
    across_weight: float,
    write: int,
    start: wp.array(dtype=wp.int32),
    out_count: wp.array(dtype=wp.int32),
    out_j: wp.array(dtype=wp.int32),
    out_weight: wp.array(dtype=float),
):
    """Launch dim (P,): the edges from point i to the points j > i within radius that stay near it over the motion
    ((frames * P,) positions, frame-major; frames 0 skips that test): their offset changes by at most max_strain
    times their distance (at least floor). With write 0, only their count, out_count[i]; with write 1, the edges
    from start[i] on: the other point and a cost 1 - |n_i . n_j| + across_weight * |e . n| (e the edge's unit
    direction, n the normal it leaves furthest along). The first term is Hoppe et al.'s (1992); the second keeps
    an orientation from jumping between two sheets a gap apart, whose normals are parallel too but whose edge runs
    along them, not along the surface.
    """
    i = wp.tid()
    p = points[i]
    ni = normals[i]
    query = wp.hash_grid_query(grid, p, radius)
    j = int(0)
    k = int(0)
    if write != 0:
        k = start[i]
    while wp.hash_grid_query_next(query, j):
        if j > i:
            d = points[j] - p
            ln = wp.length(d)
            if ln <= radius:
                if _stays_near(motion, frames, points.shape[0], i, j, d, max_strain, floor):
                    if write != 0:
                        nj = normals[j]
                        e = d / wp.max(ln, 1.0e-12)
                        across = wp.max(wp.abs(wp.dot(e, ni)), wp.abs(wp.dot(e, nj)))
                        out_j[k] = j
                        out_weight[k] = 1.0 - wp.abs(wp.dot(ni, nj)) + across_weight * across + 1.0e-6
                    k += 1
    if write == 0:
        out_count[i] = k


@wp.kernel
def group_bounds(
    points: wp.array(dtype=wp.vec3),
    offsets: wp.array(dtype=wp.int32),
    lo: wp.array2d(dtype=wp.vec3),
    hi: wp.array2d(dtype=wp.vec3),
    total: wp.array2d(dtype=wp.vec3d),
    groups: wp.array(dtype=wp.int32),
):
    """Launch dim (G, L): lane l of group g walks every L-th point of the group's slice offsets[g]:offsets[g + 1],
    from the l-th, for its bounding box lo, hi (G, L) and float64 sum total (G, L) (finite points only; an empty
    lane keeps +/-1e38 and 0), and writes g to groups (P,) at each of those points where groups has P entries.
    """
    g, lane = wp.tid()
    lanes = lo.shape[1]
    a = wp.vec3(1.0e38)
    b = wp.vec3(-1.0e38)
    s = wp.vec3d(0.0)
    for j in range(offsets[g] + lane, offsets[g + 1], lanes):
        p = points[j]
        if wp.isfinite(p):
            a = wp.min(a, p)
            b = wp.max(b, p)
            s += wp.vec3d(p)
        if groups.shape[0] > 0:
            groups[j] = g
    lo[g, lane] = a
    hi[g, lane] = b
    total[g, lane] = s


@wp.kernel
def gather_targets(
    points: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    order: wp.array(dtype=wp.int32),
    sorted_points: wp.array(dtype=wp.vec3),
    sorted_groups: wp.array(dtype=wp.int32),
):
    """Launch dim (P,): the points (P,) and their groups (P,; empty for none) taken in ``order`` (P,)."""
    i = wp.tid()
    j = order[i]
    sorted_points[i] = points[j]
    if groups.shape[0] > 0:
        sorted_groups[i] = groups[j]
