"""Local GMM L2 registration (Jian & Vemuri 2011), batched over patches (candidate x frame).

Patches are stored concatenated: source points ``src`` (S,) with ``src_patch`` (S,) naming each point's patch,
target points ``tgt`` (U,) with per-patch ranges ``tgt_start`` (P + 1,). Transforms are x -> R x + t per patch.
Gauss transforms are evaluated on the fly: no m x n matrix is ever stored.

For rigid motion the self terms of the L2 distance are constant, so the cost is the cross term
C = -1/(m n) sum_ij exp(-|R x_i + t - y_j|^2 / (4 sigma^2)) (both mixtures isotropic with variance sigma^2).
Where the points carry a colour, each mixture lives in (position, lambda * colour) and the pair's squared distance
gains lambda^2 (c_i - d_j)^2: the colour, which the rigid motion does not change, weighs the pairs, so a patch on
smooth skin is held where its texture matches rather than anywhere along the surface.
"""
import warp as wp

# forward code only: warpface differentiates nothing through these kernels, and without the adjoints each module
# compiles in about half the time and loads a smaller binary
wp.set_module_options({"enable_backward": False})


@wp.struct
class Colour:
    """Each source and target row's colour, src (S,) and tgt (U,) float32 (contrast relative to its patch's mean),
    and lambda^2, the squared scale of the colour coordinate in the patches' units; scale2 = 0 leaves colour out
    (the arrays are then never read and may hold one element).
    """

    src: wp.array(dtype=float)
    tgt: wp.array(dtype=float)
    scale2: float


@wp.func
def colour_d2(colour: Colour, s: int, j: int, d2: float):
    """The pair (source row s, target row j)'s squared distance d2 with its colour term, where colour is used."""
    if colour.scale2 > 0.0:
        dc = colour.src[s] - colour.tgt[j]
        return d2 + colour.scale2 * dc * dc
    return d2


@wp.func
def gauss_row(z: wp.vec3, tgt: wp.array(dtype=wp.vec3), start: int, end: int, inv: float, colour: Colour, s: int):
    """sum_j w_j, sum_j w_j y_j and min_j |z - y_j|^2 over targets [start, end), w_j = exp(-(|z - y_j|^2 + the
    colour term of source row s and target j) inv).
    """
    w_sum = float(0.0)
    sy = wp.vec3(0.0)
    best = float(1.0e30)
    for j in range(start, end):
        y = tgt[j]
        d2 = wp.length_sq(z - y)
        w = wp.exp(-colour_d2(colour, s, j, d2) * inv)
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
    colour: Colour,
    rows: Moments,
):
    """Launch dim (K, S): each source point's row of the Gauss-weighted moments of the correspondence field under
    each of K transform sets (rot, trans (K * P,), P = sigma's length, set k's patch p at k * P; row k * S + s), which
    :func:`sum_rows` adds up per patch. Several sets in one launch: the over-relaxed steps of one iteration.

    W = sum w_ij, sx = sum w_ij x_i, sy = sum w_ij y_j, sxy = sum w_ij x_i y_j^T with
    w_ij = exp(-(|R x_i + t - y_j|^2 + lambda^2 (c_i - d_j)^2) / (4 sigma^2)), the colour term where ``colour``
    has one; inliers counts source points with a target within 2 sigma (in position).
    """
    k, s = wp.tid()
    p = src_patch[s]
    kp = k * sigma.shape[0] + p
    x = src[s]
    z = rot[kp] * x + trans[kp]
    inv = 1.0 / (4.0 * sigma[p] * sigma[p])
    w_sum, sy, best = gauss_row(z, tgt, tgt_start[p], tgt_start[p + 1], inv, colour, s)
    store_moments(k * src.shape[0] + s, x, w_sum, sy, best, sigma[p], rows)


@wp.func
def _walk_box(z0: wp.vec3, z1: wp.vec3, r: float, two: int):
    """Centre and half-width of a query box that holds z0 +/- r and, where ``two`` != 0, z1 +/- r (with a little
    slack for rounding); z0 +/- r itself otherwise.
    """
    c = z0
    h = r
    if two != 0:
        c = 0.5 * (z0 + z1)
        h = (r + 0.5 * wp.length(z1 - z0)) * 1.0001
    return c, h


@wp.func
def _gauss_pair(z: wp.vec3, y: wp.vec3, r2: float, inv: float, w_sum: float, sy: wp.vec3, best: float,
                colour: Colour, s: int, j: int):
    """One target y's (row j) terms of a row's sums (w_sum, sy, best) for source row s transformed to z, where
    |z - y|^2 <= r2 (the reach is in position; the colour term only lowers a pair's weight).
    """
    d2 = wp.length_sq(z - y)
    if d2 <= r2:
        w = wp.exp(-colour_d2(colour, s, j, d2) * inv)
        return w_sum + w, sy + w * y, wp.min(best, d2)
    return w_sum, sy, best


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
    sets: int,
    colour: Colour,
    rows: Moments,
):
    """Launch dim (H, S), H = ceil(K / 2) for K = ``sets`` transform sets: the rows of :func:`rigid_stats`
    (P = sigma's length) for sets 2h and 2h + 1 (where K has it), summed only over targets within reach * 2 sigma.

    grid: a HashGrid over ``tgt`` whose groups are the patch indices. Pairs beyond the reach weigh at most
    exp(-reach^2) each (1.2e-4 at reach 3), so the fine scales, where almost every pair is negligible, cost a
    small fraction of the full double sum. The two sets share one walk of the grid, over a box that holds both
    of their boxes: the grid visits cells in x, y, z order, so each set meets its own pairs in the order its own
    box gives, and its sums are the same floats as from a walk of its own.
    """
    h, s = wp.tid()
    k0 = 2 * h
    k1 = wp.min(k0 + 1, sets - 1)
    P = sigma.shape[0]
    p = src_patch[s]
    x = src[s]
    z0 = rot[k0 * P + p] * x + trans[k0 * P + p]
    z1 = rot[k1 * P + p] * x + trans[k1 * P + p]
    sg = sigma[p]
    inv = 1.0 / (4.0 * sg * sg)
    r = reach * 2.0 * sg
    r2 = r * r
    w0 = float(0.0)
    w1 = float(0.0)
    sy0 = wp.vec3(0.0)
    sy1 = wp.vec3(0.0)
    best0 = float(1.0e30)
    best1 = float(1.0e30)
    two = int(k1 != k0)
    c, half = _walk_box(z0, z1, r, two)
    q = wp.hash_grid_query(grid, c, half, p)
    j = int(0)
    while wp.hash_grid_query_next(q, j):
        y = tgt[j]
        w0, sy0, best0 = _gauss_pair(z0, y, r2, inv, w0, sy0, best0, colour, s, j)
        if two != 0:
            w1, sy1, best1 = _gauss_pair(z1, y, r2, inv, w1, sy1, best1, colour, s, j)
    store_moments(k0 * src.shape[0] + s, x, w0, sy0, best0, sg, rows)
    if two != 0:
        store_moments(k1 * src.shape[0] + s, x, w1, sy1, best1, sg, rows)


@wp.kernel(enable_backward=True)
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
    out_count: wp.array2d(dtype=wp.int32),
):
    """Launch dim (P, L): how many points lie within radius of each centre (in the centre's group if >= 0), lane l
    testing the l-th of every L points the grid query visits (out_count (P, L): the caller sums the lanes). The
    lanes of a centre walk its cells together, so the walk's reads are shared and only the distance tests are split.
    """
    p, lane = wp.tid()
    c = centres[p]
    g = groups[p]
    q = wp.hash_grid_query(grid, c, radius)
    if g >= 0:
        q = wp.hash_grid_query(grid, c, radius, g)
    lanes = out_count.shape[1]
    j = int(0)
    n = int(0)
    more = int(1)
    while more == 1:
        # a round: every lane steps over the next ``lanes`` candidates and keeps its own, then all test at once
        # (a test inside the walk would run one lane at a time). The round is written out in each kernel that walks
        # this way: a Warp function gets a copy of the query, so it cannot advance the caller's walk
        mine = int(-1)
        for s in range(lanes):
            if wp.hash_grid_query_next(q, j):
                if s == lane:
                    mine = j
            else:
                more = 0
                break
        if mine >= 0:
            if wp.length(points[mine] - c) <= radius:
                n += 1
    out_count[p, lane] = n


@wp.kernel
def gather_within(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    centres: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    radius: float,
    stride: wp.array(dtype=wp.int32),
    out_start: wp.array(dtype=wp.int32),
    lanes: int,
    out_index: wp.array(dtype=wp.int32),
):
    """Launch dim (P, lanes) with block_dim = lanes (one block a centre): write every stride[p]-th point within
    radius of centre p to out_index[out_start[p]: out_start[p + 1]], in grid order: an even subsample of the ball,
    the same on every run and for every lane count.

    The lanes walk the centre's cells together, lane l testing the l-th of each round of ``lanes`` candidates; an
    exclusive scan over the block ranks the round's points within radius, so each lane knows how many came before
    its own in grid order and writes it where one thread walking the ball alone would have.
    """
    p, lane = wp.tid()
    c = centres[p]
    g = groups[p]
    q = wp.hash_grid_query(grid, c, radius)
    if g >= 0:
        q = wp.hash_grid_query(grid, c, radius, g)
    j = int(0)
    before = int(0)        # points within radius in earlier rounds (the same in every lane)
    base = out_start[p]
    end = out_start[p + 1]
    st = stride[p]
    more = int(1)
    while more == 1:
        mine = int(-1)
        for s in range(lanes):
            if wp.hash_grid_query_next(q, j):
                if s == lane:
                    mine = j
        inside = int(0)
        if mine >= 0:
            if wp.length(points[mine] - c) <= radius:
                inside = 1
        # one scan carries both counts: the points within radius (below 64 a round) and the lanes that had a
        # candidate (in units of 64)
        code = wp.tile(inside + 64 * wp.where(mine >= 0, 1, 0))
        rank = wp.untile(wp.tile_scan_exclusive(code)) % 64
        total = wp.tile_extract(wp.tile_sum(code), 0)
        k = before + rank
        if inside == 1:
            if k % st == 0:
                w = base + k / st
                if w < end:
                    out_index[w] = mine
        before += total % 64
        if total / 64 < lanes:     # a lane had no candidate: the walk is over
            more = 0


@wp.func
def _placeholder_row(out: wp.array(dtype=wp.vec3), out_patch: wp.array(dtype=wp.int32), o: int, p: int, lane: int,
                     value: float):
    """A bad patch's single row (all coordinates ``value``), written by its lane 0."""
    if lane == 0:
        out[o] = wp.vec3(value)
        out_patch[o] = p


@wp.kernel
def patch_sources(
    points: wp.array2d(dtype=wp.vec3),
    frames: wp.array(dtype=wp.int32),
    index: wp.array(dtype=wp.int32),
    start: wp.array(dtype=wp.int32),
    picked: wp.array(dtype=wp.int32),
    rotation: wp.array(dtype=wp.mat33d),
    turned: int,
    bad: wp.array(dtype=wp.int32),
    out_start: wp.array(dtype=wp.int32),
    scale: wp.float64,
    lanes: int,
    out: wp.array(dtype=wp.vec3),
    out_patch: wp.array(dtype=wp.int32),
):
    """Launch dim (F * K, lanes): the source of patch p = f K + k, pick k's reference neighbourhood
    index[start[k]:start[k + 1]] carried into frame frames[f] (points (T, N), the deformed reference points), less
    the pick's own point picked[k], in the patches' common frame: d / scale in float32, or with turned != 0
    (rotation[p] d) / scale in float64, rounded once to float32. Row i goes to out[out_start[p] + i], lane l
    writing every lanes-th; out_patch the patch of each row. A bad patch (bad[p] != 0, one output row) gets one
    row at the origin instead.
    """
    p, lane = wp.tid()
    K = picked.shape[0]
    f = frames[p // K]
    k = p % K
    o = out_start[p]
    if bad[p] != 0:
        _placeholder_row(out, out_patch, o, p, lane, 0.0)
        return
    c = points[f, picked[k]]
    lo = start[k]
    s32 = float(scale)
    for i in range(lane, start[k + 1] - lo, lanes):
        d = points[f, index[lo + i]] - c
        if turned != 0:
            out[o + i] = wp.vec3(rotation[p] * wp.vec3d(d) / scale)
        else:
            out[o + i] = d / s32
        out_patch[o + i] = p


@wp.kernel
def patch_moments(
    src: wp.array(dtype=wp.vec3),
    start: wp.array(dtype=wp.int32),
    out_sum: wp.array(dtype=wp.vec3d),
    out_outer: wp.array(dtype=wp.mat33d),
):
    """Launch dim (P,): the sum of patch p's source points src[start[p]:start[p + 1]] and of their outer products,
    in float64, added in row order (the stiffness prior's moments).
    """
    p = wp.tid()
    s = wp.vec3d(wp.float64(0.0))
    o = wp.mat33d(wp.float64(0.0))
    for r in range(start[p], start[p + 1]):
        x = wp.vec3d(src[r])
        s += x
        o += wp.outer(x, x)
    out_sum[p] = s
    out_outer[p] = o


@wp.kernel
def patch_targets(
    points: wp.array(dtype=wp.vec3),
    index: wp.array(dtype=wp.int32),
    start: wp.array(dtype=wp.int32),
    out_start: wp.array(dtype=wp.int32),
    centre: wp.array(dtype=wp.vec3d),
    bad: wp.array(dtype=wp.int32),
    scale: wp.float64,
    lanes: int,
    out: wp.array(dtype=wp.vec3),
    out_patch: wp.array(dtype=wp.int32),
):
    """Launch dim (P, lanes): patch p's targets in the patches' common frame, out[out_start[p] + i] =
    (points[index[start[p] + i]] - centre[p]) / scale (float64, rounded once to float32), lane l writing every
    lanes-th i; out_patch the patch of each row. A bad patch (bad[p] != 0, one output row) gets one row at
    (1e3, 1e3, 1e3) instead: it finds no overlap.
    """
    p, lane = wp.tid()
    n = start[p + 1] - start[p]
    o = out_start[p]
    if bad[p] != 0:
        _placeholder_row(out, out_patch, o, p, lane, 1.0e3)
        return
    c = centre[p]
    for i in range(lane, n, lanes):
        out[o + i] = wp.vec3((wp.vec3d(points[index[start[p] + i]]) - c) / scale)
        out_patch[o + i] = p


@wp.kernel
def patch_values(
    values: wp.array(dtype=float),
    index: wp.array(dtype=wp.int32),
    start: wp.array(dtype=wp.int32),
    per: int,
    out_start: wp.array(dtype=wp.int32),
    bad: wp.array(dtype=wp.int32),
    lanes: int,
    out: wp.array(dtype=float),
):
    """Launch dim (P, lanes): a value of every row of patch p, out[out_start[p] + i] = values[index[start[q] + i]]
    with q = p % per (a source patch: pick q's reference neighbourhood, the same rows in every frame) or q = p
    (per = 0: a target patch), lane l writing every lanes-th i. A bad patch (one output row) gets 0.
    """
    p, lane = wp.tid()
    o = out_start[p]
    if bad[p] != 0:
        if lane == 0:
            out[o] = 0.0
        return
    q = p
    if per > 0:
        q = p % per
    lo = start[q]
    for i in range(lane, out_start[p + 1] - o, lanes):
        out[o + i] = values[index[lo + i]]


@wp.kernel
def relative_rows(start: wp.array(dtype=wp.int32), points: wp.array(dtype=wp.vec3), values: wp.array(dtype=float)):
    """Launch dim (P,): patch p's values[start[p]:start[p + 1]] as contrast relative to their mean over the rows
    within one patch radius of its centre (points (rows,) in the patches' units: a source patch is that ball, a
    target patch twice as wide), v / mean - 1, in place (a float64 sum in row order); all zero where that mean is
    not positive. The same skin in both patches, so a colour gradient across the face gives both the same mean; a
    capture's exposure changes between frames and drops out; a plain patch keeps its small contrast, so its
    sensor noise is not blown up into a pattern.
    """
    p = wp.tid()
    lo = start[p]
    hi = start[p + 1]
    s = wp.float64(0.0)
    n = wp.float64(0.0)
    for r in range(lo, hi):
        if wp.length_sq(points[r]) <= 1.0:
            s += wp.float64(values[r])
            n += wp.float64(1.0)
    mean = s / wp.max(n, wp.float64(1.0))
    for r in range(lo, hi):
        if mean > wp.float64(1.0e-6):
            values[r] = float(wp.float64(values[r]) / mean - wp.float64(1.0))
        else:
            values[r] = 0.0


# The majorise-minimise loop of the rigid registration, on the device: per patch p the state is R (mat33d),
# t (vec3d), the objective J and the moments of (R, t); float64 as the host's Procrustes solve was. Each step
# solves the weighted Procrustes problem (with the stiffness prior), tries it over-relaxed by the step multipliers
# and keeps, per patch, whichever trial raises the objective most.


@wp.struct
class Moments64:
    """Per-patch moments in float64: W (P,), sx (P,) vec3d, sy (P,) vec3d, sxy (P,) mat33d, inliers (P,)."""

    w: wp.array(dtype=wp.float64)
    sx: wp.array(dtype=wp.vec3d)
    sy: wp.array(dtype=wp.vec3d)
    sxy: wp.array(dtype=wp.mat33d)
    inliers: wp.array(dtype=wp.float64)


@wp.struct
class Prior:
    """The stiffness prior of each patch: mu, its source point count m (P,), sum_i x_i (P,) and
    sum_i x_i x_i^T (P,), float64; mu = 0 turns it off.
    """

    mu: wp.float64
    m: wp.array(dtype=wp.float64)
    src_sum: wp.array(dtype=wp.vec3d)
    src_outer: wp.array(dtype=wp.mat33d)


@wp.kernel
def add_moments(part: Moments, first: int, acc: Moments64):
    """Launch dim (n,): acc += part in float64 (acc = part where first != 0): the partial sums of one slice of
    source points, added slice by slice in a fixed order.
    """
    i = wp.tid()
    w = wp.float64(part.w[i])
    sx = wp.vec3d(part.sx[i])
    sy = wp.vec3d(part.sy[i])
    sxy = wp.mat33d(part.sxy[i])
    inl = wp.float64(part.inliers[i])
    if first == 0:
        w = acc.w[i] + w
        sx = acc.sx[i] + sx
        sy = acc.sy[i] + sy
        sxy = acc.sxy[i] + sxy
        inl = acc.inliers[i] + inl
    acc.w[i] = w
    acc.sx[i] = sx
    acc.sy[i] = sy
    acc.sxy[i] = sxy
    acc.inliers[i] = inl


@wp.func
def exp_so3(w: wp.vec3d):
    """Rodrigues: the rotation of rotation vector w."""
    th = wp.length(w)
    K = wp.mat33d(wp.float64(0.0), -w[2], w[1], w[2], wp.float64(0.0), -w[0], -w[1], w[0], wp.float64(0.0))
    a = wp.float64(1.0)
    b = wp.float64(0.5)
    if th > wp.float64(1e-12):
        a = wp.sin(th) / th
        b = (wp.float64(1.0) - wp.cos(th)) / (th * th)
    return wp.identity(3, dtype=wp.float64) + a * K + b * (K * K)


@wp.func
def log_so3(R: wp.mat33d):
    """The rotation vector of rotation R (angles below pi)."""
    c = wp.clamp((R[0, 0] + R[1, 1] + R[2, 2] - wp.float64(1.0)) / wp.float64(2.0), wp.float64(-1.0),
                 wp.float64(1.0))
    th = wp.acos(c)
    v = wp.vec3d(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])
    s = wp.float64(0.5)
    if th > wp.float64(1e-9):
        s = th / (wp.float64(2.0) * wp.sin(wp.max(th, wp.float64(1e-9))))
    return v * s


@wp.func
def objective(p: int, W: wp.float64, R: wp.mat33d, t: wp.vec3d, a: wp.float64, sigma: wp.float64, prior: Prior):
    """The registration's objective: W, less the prior a * sum_i |R x_i + t - x_i|^2 / (4 sigma^2)."""
    if prior.mu == wp.float64(0.0):
        return W
    S = prior.src_outer[p]
    s = prior.src_sum[p]
    tr_s = S[0, 0] + S[1, 1] + S[2, 2]
    rs = R * S
    rss = (wp.float64(2.0) * tr_s - wp.float64(2.0) * (rs[0, 0] + rs[1, 1] + rs[2, 2])
           + wp.float64(2.0) * wp.dot(t, R * s - s) + prior.m[p] * wp.dot(t, t))
    return W - a * rss / (wp.float64(4.0) * sigma * sigma)


@wp.kernel
def mm_begin(state: Moments64, R: wp.array(dtype=wp.mat33d), t: wp.array(dtype=wp.vec3d), sigma: wp.float64,
             prior: Prior, a: wp.array(dtype=wp.float64), J: wp.array(dtype=wp.float64)):
    """Launch dim (P,): at a new scale, given the moments of the current (R, t), the prior's weight
    a = mu W / m and the objective.
    """
    p = wp.tid()
    W = state.w[p]
    ap = wp.float64(0.0)
    if prior.mu != wp.float64(0.0):
        ap = prior.mu * W / prior.m[p]
    a[p] = ap
    J[p] = objective(p, W, R[p], t[p], ap, sigma, prior)


@wp.kernel
def mm_trials(state: Moments64, R: wp.array(dtype=wp.mat33d), t: wp.array(dtype=wp.vec3d),
              a: wp.array(dtype=wp.float64), prior: Prior, steps: wp.array(dtype=wp.float64),
              trial_R: wp.array(dtype=wp.mat33d), trial_t: wp.array(dtype=wp.vec3d),
              trial_R32: wp.array(dtype=wp.mat33), trial_t32: wp.array(dtype=wp.vec3)):
    """Launch dim (P,): the weighted Procrustes solution (R1, t1) of the current moments (with the prior's
    terms), and the trials exp(k log(R1 R^T)) R, t + k (t1 - t) for each step multiplier k (trial k of patch p
    at k * P + p; float32 copies for the Gauss transforms).
    """
    p = wp.tid()
    P = R.shape[0]
    W = state.w[p]
    sx = state.sx[p]
    sy = state.sy[p]
    sxy = state.sxy[p]
    if prior.mu != wp.float64(0.0):
        ap = a[p]
        W = W + ap * prior.m[p]
        sx = sx + ap * prior.src_sum[p]
        sy = sy + ap * prior.src_sum[p]
        sxy = sxy + ap * prior.src_outer[p]
    Wc = wp.max(W, wp.float64(1e-30))
    xb = sx / Wc
    yb = sy / Wc
    H = sxy - W * wp.outer(xb, yb)
    U = wp.mat33d()
    sv = wp.vec3d()
    V = wp.mat33d()
    wp.svd3(H, U, sv, V)
    # R1 = V D U^T with D = diag(1, 1, sign det(V U^T)): the nearest proper rotation
    d = wp.determinant(V * wp.transpose(U))
    D = wp.identity(3, dtype=wp.float64)
    if d < wp.float64(0.0):
        D[2, 2] = wp.float64(-1.0)
    R1 = V * D * wp.transpose(U)
    t1 = yb - R1 * xb
    Rp = R[p]
    tp = t[p]
    dw = log_so3(R1 * wp.transpose(Rp))
    dt = t1 - tp
    for k in range(steps.shape[0]):
        Rk = exp_so3(steps[k] * dw) * Rp
        tk = tp + steps[k] * dt
        trial_R[k * P + p] = Rk
        trial_t[k * P + p] = tk
        trial_R32[k * P + p] = wp.mat33(Rk)
        trial_t32[k * P + p] = wp.vec3(tk)


@wp.kernel
def mm_select(trials: Moments64, trial_R: wp.array(dtype=wp.mat33d), trial_t: wp.array(dtype=wp.vec3d),
              count: int, a: wp.array(dtype=wp.float64), sigma: wp.float64, prior: Prior, state: Moments64,
              R: wp.array(dtype=wp.mat33d), t: wp.array(dtype=wp.vec3d), J: wp.array(dtype=wp.float64),
              R32: wp.array(dtype=wp.mat33), t32: wp.array(dtype=wp.vec3)):
    """Launch dim (P,): per patch, the first trial whose objective beats the best so far (any trial, where the
    patch has weight; none where it has none) becomes the state, with its moments.
    """
    p = wp.tid()
    P = R.shape[0]
    ok = state.w[p] > wp.float64(1e-12)
    best = J[p]
    if ok:
        best = wp.float64(-wp.inf)
    chosen = int(-1)
    for k in range(count):
        i = k * P + p
        Jk = objective(p, trials.w[i], trial_R[i], trial_t[i], a[p], sigma, prior)
        if ok and Jk > best:
            best = Jk
            chosen = i
    if ok:
        J[p] = best
    if chosen >= 0:
        R[p] = trial_R[chosen]
        t[p] = trial_t[chosen]
        state.w[p] = trials.w[chosen]
        state.sx[p] = trials.sx[chosen]
        state.sy[p] = trials.sy[chosen]
        state.sxy[p] = trials.sxy[chosen]
    R32[p] = wp.mat33(R[p])
    t32[p] = wp.vec3(t[p])
