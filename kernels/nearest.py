"""Hash-grid neighbourhood queries: nearest point, radius sums, normal estimation and temporal correlation.

All grids may be grouped: ``group`` selects one frame's points of a grid built over several frames.
A negative group queries every point of the grid.
"""
import warp as wp


@wp.func
def _query(grid: wp.uint64, p: wp.vec3, radius: float, group: int):
    if group >= 0:
        return wp.hash_grid_query(grid, p, radius, group)
    return wp.hash_grid_query(grid, p, radius)


@wp.kernel
def nearest_within(
    grid: wp.uint64,
    queries: wp.array(dtype=wp.vec3),
    query_group: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    targets: wp.array(dtype=wp.vec3),
    radius: float,
    query_normals: wp.array(dtype=wp.vec3),
    target_normals: wp.array(dtype=wp.vec3),
    min_cos: float,
    facing: int,
    out_dist: wp.array(dtype=float),
    out_index: wp.array(dtype=wp.int32),
):
    """Launch dim (A,): for query ``q = active[a]``, the nearest target within ``radius``.

    With ``facing`` != 0, only targets whose normal is within acos(min_cos) of the query's count (normals (Q,) and
    (P,)); that keeps a match from crossing to a facing surface, the lower lip for the upper. Otherwise the normal
    arrays are not read (pass empty ones).
    Writes out_index[q] = -1 where no target lies within radius; the caller retries those with a larger one.
    The answer is exact whenever it is found, since every target within radius is visited.
    """
    a = wp.tid()
    q = active[a]
    p = queries[q]
    nq = wp.vec3(0.0)
    if facing != 0:
        nq = query_normals[q]
    # squared distances: one square root per query, not per target visited
    best = radius * radius
    best_i = int(-1)
    query = _query(grid, p, radius, query_group[q])
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if facing != 0:
            if wp.dot(target_normals[j], nq) < min_cos:
                continue
        d = wp.length_sq(targets[j] - p)
        if d < best or (d == best and (best_i < 0 or j < best_i)):
            best = d
            best_i = j
    out_dist[q] = wp.sqrt(best)
    out_index[q] = best_i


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
    order: wp.array(dtype=wp.int32),
    first: int,
    out_normals: wp.array(dtype=wp.vec3),
):
    """Launch dim (n,): unit normal of points order[first .. first + n - 1] from the PCA of their neighbours within
    radius (the eigenvector of the smallest covariance eigenvalue). Sign is arbitrary. order (P,): a permutation of
    the points, for speed only.
    """
    i = order[first + wp.tid()]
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
    out_normals[i] = nrm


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
def neighbourhood_correlation(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    series: wp.array2d(dtype=float),
    queries: wp.array(dtype=wp.int32),
    radius: float,
    out_corr: wp.array(dtype=float),
):
    """Launch dim (C,): mean Pearson correlation between the (standardised) time series of query point
    ``queries[c]`` and those of its neighbours within radius. series (N, T), each row zero-mean unit-norm.
    """
    c = wp.tid()
    i = queries[c]
    p = points[i]
    T = series.shape[1]
    query = wp.hash_grid_query(grid, p, radius)
    j = int(0)
    acc = float(0.0)
    k = float(0.0)
    while wp.hash_grid_query_next(query, j):
        if j != i and wp.length(points[j] - p) <= radius:
            dot = float(0.0)
            for t in range(T):
                dot += series[i, t] * series[j, t]
            acc += dot
            k += 1.0
    if k > 0.0:
        out_corr[c] = acc / k
    else:
        out_corr[c] = 0.0


@wp.kernel
def project_to_plane(
    queries: wp.array(dtype=wp.vec3),
    nearest: wp.array(dtype=wp.int32),
    targets: wp.array(dtype=wp.vec3),
    target_normals: wp.array(dtype=wp.vec3),
    max_step: float,
    out: wp.array(dtype=wp.vec3),
):
    """Launch dim (Q,): move each query along its nearest target's normal onto that target's tangent plane,
    by at most max_step (a larger gap is an occlusion or a hole, not surface noise).
    """
    i = wp.tid()
    q = queries[i]
    j = nearest[i]
    if j >= 0:
        n = target_normals[j]
        d = wp.dot(q - targets[j], n)
        if wp.abs(d) <= max_step:
            q = q - d * n
    out[i] = q


@wp.kernel
def propagate_orientation(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    settled: wp.array(dtype=wp.int32),
    radius: float,
    min_cos: float,
    out_normals: wp.array(dtype=wp.vec3),
    out_settled: wp.array(dtype=wp.int32),
):
    """Launch dim (P,): a point whose normal's sign is not settled takes the sign that agrees with the settled
    normals within radius whose lines lie within min_cos of its own (their sum, weighted by closeness and by that
    agreement: the side spreads along smooth surface, not across a fold where two sheets touch), and is settled
    from then on; others are copied.
    """
    i = wp.tid()
    n = normals[i]
    out_normals[i] = n
    out_settled[i] = settled[i]
    if settled[i] != 0:
        return
    p = points[i]
    query = wp.hash_grid_query(grid, p, radius)
    j = int(0)
    acc = wp.vec3(0.0)
    found = int(0)
    while wp.hash_grid_query_next(query, j):
        if settled[j] != 0:
            d = wp.length(points[j] - p)
            c = wp.abs(wp.dot(normals[j], n))
            if d <= radius and c >= min_cos:
                acc += (1.0 - d / radius) * c * normals[j]
                found = 1
    if found != 0:
        if wp.dot(acc, n) < 0.0:
            out_normals[i] = -n
        out_settled[i] = 1
