"""Dense radial-basis-function evaluation.

Kernel ids (``kind``), with r the distance and ``eps`` the shape parameter (1/width):

====  ===========  =============================================
0     gaussian     exp(-(eps r)^2)
1     paper        exp(-eps r) * eps / sqrt(2 pi)  (paper eq. 5, sigma = 1/eps)
2     thin_plate   r^2 log r
3     linear       -r          (biharmonic in 3-D)
4     cubic        r^3
====  ===========  =============================================

The affine part is stored as four vec3 rows ``(b, a_x, a_y, a_z)`` so that
``affine(x) = b + x.x a_x + x.y a_y + x.z a_z``.
"""
import warp as wp

GAUSSIAN = wp.constant(0)
PAPER = wp.constant(1)
THIN_PLATE = wp.constant(2)
LINEAR = wp.constant(3)
CUBIC = wp.constant(4)


@wp.func
def rbf_phi(r: float, kind: int, eps: float):
    """The radial kernel of ``kind`` (warpface.rbf._KIND) at distance r with shape parameter eps."""
    if kind == 0:
        s = eps * r
        return wp.exp(-s * s)
    if kind == 1:
        return wp.exp(-eps * r) * eps * 0.3989422804014327
    if kind == 2:
        if r > 1.0e-20:
            return r * r * wp.log(r)
        return 0.0
    if kind == 3:
        return -r
    return r * r * r


# exp(-50) is 2e-22: a term this small changes no float32 sum of displacements and positions, and skipping it saves
# the exponential, which is slow where it underflows (beyond about 9 widths)
NEGLIGIBLE = wp.constant(50.0)


@wp.func
def rbf_negligible(r: float, kind: int, eps: float):
    """Whether the decaying kernels (gaussian, paper) are below exp(-NEGLIGIBLE) at distance r."""
    if kind == 0:
        s = eps * r
        return s * s > NEGLIGIBLE
    if kind == 1:
        return eps * r > NEGLIGIBLE
    return False


@wp.struct
class RBFMaps:
    """T per-frame maps x -> [x +] affine_t(x) + sum_j phi(|(x, lip) - (c_tj, lip_tj)|; eps s_tj) w_tj.

    centres, coeffs (T, M) vec3; affine (T, 4) vec3 rows (b, a_x, a_y, a_z); scales (T, M) per-centre multipliers of
    eps (all ones for one width); centre_lip (T, M) the centres' lip coordinate (warpface.lips; zeros for plain 3-D
    distances); kind: the kernel id; add_input: 1 in displacement mode (the map adds x).
    """

    centres: wp.array2d(dtype=wp.vec3)
    coeffs: wp.array2d(dtype=wp.vec3)
    affine: wp.array2d(dtype=wp.vec3)
    scales: wp.array2d(dtype=float)
    centre_lip: wp.array2d(dtype=float)
    kind: int
    eps: float
    add_input: int


@wp.func
def rbf_map(maps: RBFMaps, t: int, x: wp.vec3, lip: float):
    """Frame t's map at x, whose lip coordinate is ``lip``."""
    acc = maps.affine[t, 0] + x[0] * maps.affine[t, 1] + x[1] * maps.affine[t, 2] + x[2] * maps.affine[t, 3]
    m = maps.centres.shape[1]
    for j in range(m):
        dl = lip - maps.centre_lip[t, j]
        r = wp.sqrt(wp.length_sq(x - maps.centres[t, j]) + dl * dl)
        e = maps.eps * maps.scales[t, j]
        if rbf_negligible(r, maps.kind, e):
            continue
        acc += rbf_phi(r, maps.kind, e) * maps.coeffs[t, j]
    if maps.add_input != 0:
        acc = acc + x
    return acc


@wp.kernel
def deform_shared_points(
    points: wp.array(dtype=wp.vec3),
    point_lip: wp.array(dtype=float),
    maps: RBFMaps,
    out: wp.array2d(dtype=wp.vec3),
):
    """Launch dim (T, N): out[t, i] = map_t(points[i]); points, point_lip (N,), out (T, N)."""
    t, i = wp.tid()
    out[t, i] = rbf_map(maps, t, points[i], point_lip[i])


@wp.kernel
def deform_framed_points(
    points: wp.array(dtype=wp.vec3),
    point_frame: wp.array(dtype=wp.int32),
    point_lip: wp.array(dtype=float),
    maps: RBFMaps,
    out: wp.array(dtype=wp.vec3),
):
    """Launch dim (P,): each point deformed by the map of its own frame; points, point_frame, point_lip, out (P,)."""
    p = wp.tid()
    out[p] = rbf_map(maps, point_frame[p], points[p], point_lip[p])


# frames per thread of the shared-centre evaluation: each kernel value serves this many frames' weights
FRAME_BLOCK = wp.constant(8)


@wp.struct
class SharedMaps:
    """T per-frame maps that share their centres, widths and lip coordinates (the forward direction F^0 -> F^t):
    each kernel value phi(|x - c_j|) is computed once and weights FRAME_BLOCK frames' coefficients.

    centres (M,) vec3; scales, centre_lip (M,); coeffs (M, B * 8) vec3, column t the weight of frame t (zero past
    the last frame); affine (T, 4) vec3 rows; frames: T; kind, eps, add_input as in RBFMaps.
    """

    centres: wp.array(dtype=wp.vec3)
    scales: wp.array(dtype=float)
    centre_lip: wp.array(dtype=float)
    coeffs: wp.array2d(dtype=wp.vec3)
    affine: wp.array2d(dtype=wp.vec3)
    frames: int
    kind: int
    eps: float
    add_input: int


@wp.func
def _affine(maps: SharedMaps, t: int, x: wp.vec3):
    tt = wp.min(t, maps.frames - 1)
    return maps.affine[tt, 0] + x[0] * maps.affine[tt, 1] + x[1] * maps.affine[tt, 2] + x[2] * maps.affine[tt, 3]


@wp.func
def _store(maps: SharedMaps, t: int, i: int, x: wp.vec3, y: wp.vec3, out: wp.array2d(dtype=wp.vec3)):
    if t < maps.frames:
        if maps.add_input != 0:
            out[t, i] = y + x
        else:
            out[t, i] = y


@wp.kernel
def deform_shared_centres(
    points: wp.array(dtype=wp.vec3),
    point_lip: wp.array(dtype=float),
    first: int,
    maps: SharedMaps,
    out: wp.array2d(dtype=wp.vec3),
):
    """Launch dim (B, n): out[8 b + r, first + i] = map_{8b+r}(points[first + i]) for the block's 8 frames; points,
    point_lip (N,), out (T, N). The same arithmetic, term by term, as ``deform_shared_points``.
    """
    b, k = wp.tid()
    i = first + k
    x = points[i]
    lip = point_lip[i]
    t = b * FRAME_BLOCK
    a0 = _affine(maps, t, x)
    a1 = _affine(maps, t + 1, x)
    a2 = _affine(maps, t + 2, x)
    a3 = _affine(maps, t + 3, x)
    a4 = _affine(maps, t + 4, x)
    a5 = _affine(maps, t + 5, x)
    a6 = _affine(maps, t + 6, x)
    a7 = _affine(maps, t + 7, x)
    m = maps.centres.shape[0]
    for j in range(m):
        dl = lip - maps.centre_lip[j]
        d = wp.sqrt(wp.length_sq(x - maps.centres[j]) + dl * dl)
        e = maps.eps * maps.scales[j]
        if rbf_negligible(d, maps.kind, e):
            continue
        phi = rbf_phi(d, maps.kind, e)
        a0 += phi * maps.coeffs[j, t]
        a1 += phi * maps.coeffs[j, t + 1]
        a2 += phi * maps.coeffs[j, t + 2]
        a3 += phi * maps.coeffs[j, t + 3]
        a4 += phi * maps.coeffs[j, t + 4]
        a5 += phi * maps.coeffs[j, t + 5]
        a6 += phi * maps.coeffs[j, t + 6]
        a7 += phi * maps.coeffs[j, t + 7]
    _store(maps, t, i, x, a0, out)
    _store(maps, t + 1, i, x, a1, out)
    _store(maps, t + 2, i, x, a2, out)
    _store(maps, t + 3, i, x, a3, out)
    _store(maps, t + 4, i, x, a4, out)
    _store(maps, t + 5, i, x, a5, out)
    _store(maps, t + 6, i, x, a6, out)
    _store(maps, t + 7, i, x, a7, out)


# The tiled kernels (GPU): a block of TILE_THREADS threads stages TILE_CENTRES centres at a time in shared memory, and
# each thread deforms TILE_POINTS points, so one read of a centre and its weights serves TILE_POINTS kernel values
# (forward: TILE_POINTS x FRAME_BLOCK frames) instead of one. Each point's sum runs in the order of rbf_map's, term
# by term, so the tiled and the per-thread kernels give the same floats.
TILE_THREADS = wp.constant(128)
TILE_POINTS = wp.constant(4)
TILE_CENTRES = wp.constant(64)
# one centre's weights for the FRAME_BLOCK frames of a block, a frame a row
mat83 = wp.types.matrix(shape=(8, 3), dtype=float)


@wp.func
def _tile_point(first: int, k: int, s: int):
    """Index of thread k's point s in a launch whose blocks start at ``first``: a block's TILE_THREADS threads take
    TILE_THREADS consecutive points at a time (coalesced reads and writes).
    """
    block = k // TILE_THREADS
    return first + (block * TILE_POINTS + s) * TILE_THREADS + k % TILE_THREADS


@wp.func
def _shared_affine(maps: SharedMaps, t: int, x: wp.vec3):
    return wp.matrix_from_rows(_affine(maps, t, x), _affine(maps, t + 1, x), _affine(maps, t + 2, x),
                               _affine(maps, t + 3, x), _affine(maps, t + 4, x), _affine(maps, t + 5, x),
                               _affine(maps, t + 6, x), _affine(maps, t + 7, x))


@wp.func
def _shared_term(acc: mat83, x: wp.vec3, lip: float, c: wp.vec3, c_lip: float, e: float, kind: int, w: mat83):
    dl = lip - c_lip
    d = wp.sqrt(wp.length_sq(x - c) + dl * dl)
    if rbf_negligible(d, kind, e):
        return acc
    return acc + rbf_phi(d, kind, e) * w


@wp.func
def _shared_store(maps: SharedMaps, t: int, i: int, n: int, x: wp.vec3, acc: mat83, out: wp.array2d(dtype=wp.vec3)):
    if i < n:
        for r in range(8):
            _store(maps, t + r, i, x, acc[r], out)


@wp.kernel
def deform_shared_centres_tiled(
    points: wp.array(dtype=wp.vec3),
    point_lip: wp.array(dtype=float),
    first: int,
    n: int,
    maps: SharedMaps,
    weights: wp.array2d(dtype=mat83),
    out: wp.array2d(dtype=wp.vec3),
):
    """Launch dim (B, K) with block_dim TILE_THREADS, K a multiple of it: ``deform_shared_centres`` for the points
    first..first + n - 1, TILE_POINTS a thread. weights (M, B): maps.coeffs seen as each centre's FRAME_BLOCK
    frames' weights.
    """
    b, k = wp.tid()
    t = b * FRAME_BLOCK
    i0 = _tile_point(first, k, 0)
    i1 = _tile_point(first, k, 1)
    i2 = _tile_point(first, k, 2)
    i3 = _tile_point(first, k, 3)
    end = first + n - 1
    x0 = points[wp.min(i0, end)]
    x1 = points[wp.min(i1, end)]
    x2 = points[wp.min(i2, end)]
    x3 = points[wp.min(i3, end)]
    l0 = point_lip[wp.min(i0, end)]
    l1 = point_lip[wp.min(i1, end)]
    l2 = point_lip[wp.min(i2, end)]
    l3 = point_lip[wp.min(i3, end)]
    a0 = _shared_affine(maps, t, x0)
    a1 = _shared_affine(maps, t, x1)
    a2 = _shared_affine(maps, t, x2)
    a3 = _shared_affine(maps, t, x3)
    m = maps.centres.shape[0]
    for j0 in range(0, m, TILE_CENTRES):
        cs = wp.tile_load(maps.centres, shape=TILE_CENTRES, offset=j0, storage="shared")
        ls = wp.tile_load(maps.centre_lip, shape=TILE_CENTRES, offset=j0, storage="shared")
        ss = wp.tile_load(maps.scales, shape=TILE_CENTRES, offset=j0, storage="shared")
        ws = wp.tile_load(weights, shape=(TILE_CENTRES, 1), offset=(j0, b), storage="shared")
        for jj in range(wp.min(TILE_CENTRES, m - j0)):
            c = cs[jj]
            c_lip = ls[jj]
            e = maps.eps * ss[jj]
            w = ws[jj, 0]
            a0 = _shared_term(a0, x0, l0, c, c_lip, e, maps.kind, w)
            a1 = _shared_term(a1, x1, l1, c, c_lip, e, maps.kind, w)
            a2 = _shared_term(a2, x2, l2, c, c_lip, e, maps.kind, w)
            a3 = _shared_term(a3, x3, l3, c, c_lip, e, maps.kind, w)
    _shared_store(maps, t, i0, first + n, x0, a0, out)
    _shared_store(maps, t, i1, first + n, x1, a1, out)
    _shared_store(maps, t, i2, first + n, x2, a2, out)
    _shared_store(maps, t, i3, first + n, x3, a3, out)


@wp.func
def _framed_term(acc: wp.vec3, x: wp.vec3, lip: float, c: wp.vec3, c_lip: float, e: float, kind: int, w: wp.vec3):
    dl = lip - c_lip
    r = wp.sqrt(wp.length_sq(x - c) + dl * dl)
    if rbf_negligible(r, kind, e):
        return acc
    return acc + rbf_phi(r, kind, e) * w


@wp.func
def _framed_start(maps: RBFMaps, t: int, x: wp.vec3):
    return maps.affine[t, 0] + x[0] * maps.affine[t, 1] + x[1] * maps.affine[t, 2] + x[2] * maps.affine[t, 3]


@wp.func
def _framed_store(maps: RBFMaps, tb: int, p: int, n: int, f: int, x: wp.vec3, lip: float, acc: wp.vec3,
                  out: wp.array(dtype=wp.vec3)):
    """Point p's result: the block frame's sum, or (a point of another frame) rbf_map's."""
    if p < n:
        y = acc
        if f != tb:
            y = rbf_map(maps, f, x, lip)
        elif maps.add_input != 0:
            y = acc + x
        out[p] = y


@wp.kernel
def deform_framed_points_tiled(
    points: wp.array(dtype=wp.vec3),
    point_frame: wp.array(dtype=wp.int32),
    point_lip: wp.array(dtype=float),
    maps: RBFMaps,
    out: wp.array(dtype=wp.vec3),
):
    """Launch dim (K,) with block_dim TILE_THREADS, K a multiple of it: ``deform_framed_points``, TILE_POINTS a
    thread. A block stages the centres of its first point's frame; its points of that frame (all of them where the
    points come frame by frame) sum from shared memory, any other point by rbf_map.
    """
    k = wp.tid()
    n = points.shape[0]
    end = n - 1
    p0 = _tile_point(0, k, 0)
    p1 = _tile_point(0, k, 1)
    p2 = _tile_point(0, k, 2)
    p3 = _tile_point(0, k, 3)
    tb = point_frame[wp.min(_tile_point(0, (k // TILE_THREADS) * TILE_THREADS, 0), end)]
    f0 = point_frame[wp.min(p0, end)]
    f1 = point_frame[wp.min(p1, end)]
    f2 = point_frame[wp.min(p2, end)]
    f3 = point_frame[wp.min(p3, end)]
    x0 = points[wp.min(p0, end)]
    x1 = points[wp.min(p1, end)]
    x2 = points[wp.min(p2, end)]
    x3 = points[wp.min(p3, end)]
    l0 = point_lip[wp.min(p0, end)]
    l1 = point_lip[wp.min(p1, end)]
    l2 = point_lip[wp.min(p2, end)]
    l3 = point_lip[wp.min(p3, end)]
    a0 = _framed_start(maps, tb, x0)
    a1 = _framed_start(maps, tb, x1)
    a2 = _framed_start(maps, tb, x2)
    a3 = _framed_start(maps, tb, x3)
    m = maps.centres.shape[1]
    for j0 in range(0, m, TILE_CENTRES):
        cs = wp.tile_load(maps.centres, shape=(1, TILE_CENTRES), offset=(tb, j0), storage="shared")
        ls = wp.tile_load(maps.centre_lip, shape=(1, TILE_CENTRES), offset=(tb, j0), storage="shared")
        ss = wp.tile_load(maps.scales, shape=(1, TILE_CENTRES), offset=(tb, j0), storage="shared")
        ws = wp.tile_load(maps.coeffs, shape=(1, TILE_CENTRES), offset=(tb, j0), storage="shared")
        for jj in range(wp.min(TILE_CENTRES, m - j0)):
            c = cs[0, jj]
            c_lip = ls[0, jj]
            e = maps.eps * ss[0, jj]
            w = ws[0, jj]
            a0 = _framed_term(a0, x0, l0, c, c_lip, e, maps.kind, w)
            a1 = _framed_term(a1, x1, l1, c, c_lip, e, maps.kind, w)
            a2 = _framed_term(a2, x2, l2, c, c_lip, e, maps.kind, w)
            a3 = _framed_term(a3, x3, l3, c, c_lip, e, maps.kind, w)
    _framed_store(maps, tb, p0, n, f0, x0, l0, a0, out)
    _framed_store(maps, tb, p1, n, f1, x1, l1, a1, out)
    _framed_store(maps, tb, p2, n, f2, x2, l2, a2, out)
    _framed_store(maps, tb, p3, n, f3, x3, l3, a3, out)
