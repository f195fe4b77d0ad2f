"""Local GMM L2 registration (Jian & Vemuri 2011), batched over patches (candidate x frame).

Patches are stored concatenated: source points ``src`` (S,) with ``src_patch`` (S,) naming each point's patch,
target points ``tgt`` (U,) with per-patch ranges ``tgt_start`` (P + 1,). Transforms are x -> R x + t per patch.
Gauss transforms are evaluated on the fly: no m x n matrix is ever stored.

For rigid motion the self terms of the L2 distance are constant, so the cost is the cross term
C = -1/(m n) sum_ij exp(-|R x_i + t - y_j|^2 / (4 sigma^2)) (both mixtures isotropic with variance sigma^2).
"""
import warp as wp


@wp.func
def gauss_row(z: wp.vec3, tgt: wp.array(dtype=wp.vec3), start: int, end: int, inv: float):
    """sum_j w_j, sum_j w_j y_j and min_j |z - y_j|^2 over targets [start, end), w_j = exp(-|z - y_j|^2 inv)."""
    w_sum = float(0.0)
    sy = wp.vec3(0.0)
    best = float(1.0e30)
    for j in range(start, end):
        y = tgt[j]
        d2 = wp.length_sq(z - y)
        w = wp.exp(-d2 * inv)
        w_sum += w
        sy += w * y
        best = wp.min(best, d2)
    return w_sum, sy, best


@wp.struct
class Moments:
    """Gauss-weighted moments of a correspondence field, one entry per source point (rows) or per patch: W (n,),
    sx (n,) vec3, sy (n,) vec3, sxy (n,) mat33 and the inlier count (n,).
    """

    w: wp.array(dtype=float)
    sx: wp.array(dtype=wp.vec3)
    sy: wp.array(dtype=wp.vec3)
    sxy: wp.array(dtype=wp.mat33)
    inliers: wp.array(dtype=float)


@wp.func
def store_moments(
    r: int,
    x: wp.vec3,
    w_sum: float,
    sy: wp.vec3,
    best: float,
    sigma: float,
    rows: Moments,
):
    """Write source point x's row sums to row r; it counts as an inlier with a target within 2 sigma. Rows, not
    atomic sums: the order of float atomics differs between CUDA runs, and tracking must repeat exactly.
    """
    rows.w[r] = w_sum
    rows.sx[r] = w_sum * x
    rows.sy[r] = sy
    rows.sxy[r] = wp.outer(x, sy)
    if best <= 4.0 * sigma * sigma:
        rows.inliers[r] = 1.0
    else:
        rows.inliers[r] = 0.0


@wp.kernel
def sum_rows(
    src_start: wp.array(dtype=wp.int32),
    first: int,
    count: int,
    rows: Moments,
    out: Moments,
):
    """Launch dim (K, P): patch p's moments under transform set k, the rows of its source points in order (a fixed
    summation order on every device). The rows hold source points first .. first + count - 1, set k's at
    k * count; src_start (P + 1,) the patch ranges; out holds set k's patches at k * P.
    """
    k, p = wp.tid()
    lo = wp.max(src_start[p], first)
    hi = wp.min(src_start[p + 1], first + count)
    base = k * count - first
    w = float(0.0)
    sx = wp.vec3(0.0)
    sy = wp.vec3(0.0)
    sxy = wp.mat33(0.0)
    inl = float(0.0)
    for j in range(lo, hi):
        r = base + j
        w += rows.w[r]
        sx += rows.sx[r]
        sy += rows.sy[r]
        sxy += rows.sxy[r]
        inl += rows.inliers[r]
    o = k * (src_start.shape[0] - 1) + p
    out.w[o] = w
    out.sx[o] = sx
    out.sy[o] = sy
    out.sxy[o] = sxy
    out.inliers[o] = inl


@wp.kernel
def rigid_stats(
    src: wp.array(dtype=wp.vec3),
    src_patch: wp.array(dtype=wp.int32),
    tgt: wp.array(dtype=wp.vec3),
    tgt_start: wp.array(dtype=wp.int32),
    rot: wp.array(dtype=wp.mat33),
    trans: wp.array(dtype=wp.vec3),
    sigma: wp.array(dtype=float),
    rows: Moments,
):
    """Launch dim (K, S): each source point's row of the Gauss-weighted moments of the correspondence field under
    each of K transform sets (rot, trans (K * P,), P = sigma's length, set k's patch p at k * P; row k * S + s), which
    :func:`sum_rows` adds up per patch. Several sets in one launch: the over-relaxed steps of one iteration.

    W = sum w_ij, sx = sum w_ij x_i, sy = sum w_ij y_j, sxy = sum w_ij x_i y_j^T with
    w_ij = exp(-|R x_i + t - y_j|^2 / (4 sigma^2)); inliers counts source points with a target within 2 sigma.
    """
    k, s = wp.tid()
    p = src_patch[s]
    kp = k * sigma.shape[0] + p
    x = src[s]
    z = rot[kp] * x + trans[kp]
    inv = 1.0 / (4.0 * sigma[p] * sigma[p])
    w_sum, sy, best = gauss_row(z, tgt, tgt_start[p], tgt_start[p + 1], inv)
    store_moments(k * src.shape[0] + s, x, w_sum, sy, best, sigma[p], rows)


@wp.kernel
def rigid_stats_cutoff(
    grid: wp.uint64,
    src: wp.array(dtype=wp.vec3),
    src_patch: wp.array(dtype=wp.int32),
    tgt: wp.array(dtype=wp.vec3),
    rot: wp.array(dtype=wp.mat33),
    trans: wp.array(dtype=wp.vec3),
    sigma: wp.array(dtype=float),
    reach: float,
    rows: Moments,
):
    """Launch dim (K, S): the rows of :func:`rigid_stats` (P = sigma's length), summed only over targets within
    reach * 2 sigma.

    grid: a HashGrid over ``tgt`` whose groups are the patch indices. Pairs beyond the reach weigh at most
    exp(-reach^2) each (1.2e-4 at reach 3), so the fine scales, where almost every pair is negligible, cost a
    small fraction of the full double sum.
    """
    k, s = wp.tid()
    p = src_patch[s]
    kp = k * sigma.shape[0] + p
    x = src[s]
    z = rot[kp] * x + trans[kp]
    sg = sigma[p]
    inv = 1.0 / (4.0 * sg * sg)
    r = reach * 2.0 * sg
    r2 = r * r
    w_sum = float(0.0)
    sy = wp.vec3(0.0)
    best = float(1.0e30)
    q = wp.hash_grid_query(grid, z, r, p)
    j = int(0)
    while wp.hash_grid_query_next(q, j):
        y = tgt[j]
        d2 = wp.length_sq(z - y)
        if d2 <= r2:
            w = wp.exp(-d2 * inv)
            w_sum += w
            sy += w * y
            best = wp.min(best, d2)
    store_moments(k * src.shape[0] + s, x, w_sum, sy, best, sg, rows)


@wp.kernel
def rigid_cost(
    src: wp.array(dtype=wp.vec3),
    src_patch: wp.array(dtype=wp.int32),
    tgt: wp.array(dtype=wp.vec3),
    tgt_start: wp.array(dtype=wp.int32),
    rot: wp.array(dtype=wp.mat33),
    trans: wp.array(dtype=wp.vec3),
    sigma: wp.array(dtype=float),
    norm: wp.array(dtype=float),
    out_cost: wp.array(dtype=float),
):
    """Launch dim (S,): out_cost[p] += -norm[p] * sum_j exp(-|R x_s + t - y_j|^2 / (4 sigma^2)); differentiable
    (used with wp.Tape to check the analytic gradient). norm[p] = 1 / (m n).
    """
    s = wp.tid()
    p = src_patch[s]
    z = rot[p] * src[s] + trans[p]
    inv = 1.0 / (4.0 * sigma[p] * sigma[p])
    acc = float(0.0)
    for j in range(tgt_start[p], tgt_start[p + 1]):
        acc += wp.exp(-wp.length_sq(z - tgt[j]) * inv)
    wp.atomic_add(out_cost, p, -norm[p] * acc)


@wp.kernel
def count_within(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    centres: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    radius: float,
    out_count: wp.array(dtype=wp.int32),
):
    """Launch dim (P,): how many points lie within radius of each centre (in the centre's group if >= 0)."""
    p = wp.tid()
    c = centres[p]
    g = groups[p]
    q = wp.hash_grid_query(grid, c, radius)
    if g >= 0:
        q = wp.hash_grid_query(grid, c, radius, g)
    j = int(0)
    n = int(0)
    while wp.hash_grid_query_next(q, j):
        if wp.length(points[j] - c) <= radius:
            n += 1
    out_count[p] = n


@wp.kernel
def gather_within(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    centres: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    radius: float,
    stride: wp.array(dtype=wp.int32),
    out_start: wp.array(dtype=wp.int32),
    out_index: wp.array(dtype=wp.int32),
):
    """Launch dim (P,): write every stride[p]-th point within radius of centre p to out_index[out_start[p]:
    out_start[p + 1]], in grid order: an even subsample of the ball, the same on every run.
    """
    p = wp.tid()
    c = centres[p]
    g = groups[p]
    q = wp.hash_grid_query(grid, c, radius)
    if g >= 0:
        q = wp.hash_grid_query(grid, c, radius, g)
    j = int(0)
    k = int(0)
    w = out_start[p]
    end = out_start[p + 1]
    st = stride[p]
    while wp.hash_grid_query_next(q, j):
        if wp.length(points[j] - c) <= radius:
            if k % st == 0 and w < end:
                out_index[w] = j
                w += 1
            k += 1


@wp.kernel
def gather_patch_points(
    points: wp.array2d(dtype=wp.vec3),
    frame: wp.array(dtype=wp.int32),
    index: wp.array(dtype=wp.int32),
    patch: wp.array(dtype=wp.int32),
    centre: wp.array(dtype=wp.vec3),
    inv_scale: float,
    out: wp.array(dtype=wp.vec3),
):
    """Launch dim (S,): out[s] = (points[frame[s], index[s]] - centre[patch[s]]) * inv_scale, the common
    normalisation of a patch pair.
    """
    s = wp.tid()
    out[s] = (points[frame[s], index[s]] - centre[patch[s]]) * inv_scale


@wp.kernel
def normalise_points(
    points: wp.array(dtype=wp.vec3),
    index: wp.array(dtype=wp.int32),
    patch: wp.array(dtype=wp.int32),
    centre: wp.array(dtype=wp.vec3),
    inv_scale: float,
    out: wp.array(dtype=wp.vec3),
):
    """Launch dim (U,): out[u] = (points[index[u]] - centre[patch[u]]) * inv_scale."""
    u = wp.tid()
    out[u] = (points[index[u]] - centre[patch[u]]) * inv_scale
