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

# forward code only: warpface differentiates nothing through these kernels, and without the adjoints each module
# compiles in about half the time and loads a smaller binary
wp.set_module_options({"enable_backward": False})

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


# one centre of a frame's map, read as one record: (c_x, c_y, c_z, lip, w_x, w_y, w_z, eps s)
centre_record = wp.types.vector(length=8, dtype=float)


@wp.struct
class RBFMaps:
    """T per-frame maps x -> [x +] affine_t(x) + sum_j phi(|(x, lip) - (c_tj, lip_tj)|; e_tj) w_tj.

    centres (T, M) centre_record: each centre's position c_tj, lip coordinate lip_tj (warpface.lips; 0 for plain 3-D
    distances), coefficient w_tj and shape parameter e_tj = eps s_tj (float32 product of the shape parameter and the
    centre's multiplier); affine (T, 4) vec3 rows (b, a_x, a_y, a_z); kind: the kernel id; add_input: 1 in
    displacement mode (the map adds x).
    """

    centres: wp.array2d(dtype=centre_record)
    affine: wp.array2d(dtype=wp.vec3)
    kind: int
    add_input: int


@wp.func
def rbf_map(maps: RBFMaps, t: int, x: wp.vec3, lip: float):
    """Frame t's map at x, whose lip coordinate is ``lip``."""
    acc = maps.affine[t, 0] + x[0] * maps.affine[t, 1] + x[1] * maps.affine[t, 2] + x[2] * maps.affine[t, 3]
    m = maps.centres.shape[1]
    for j in range(m):
        c = maps.centres[t, j]
        dl = lip - c[3]
        r = wp.sqrt(wp.length_sq(x - wp.vec3(c[0], c[1], c[2])) + dl * dl)
        e = c[7]
        if rbf_negligible(r, maps.kind, e):
            continue
        acc += rbf_phi(r, maps.kind, e) * wp.vec3(c[4], c[5], c[6])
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


# points per thread of the framed evaluation: the points of one frame in a block share each centre's loads
FRAMED_BLOCK = wp.constant(4)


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


# The forward direction as a matrix product (CUDA): out (TILE_POINTS x 3F) = Phi (TILE_POINTS x M) W (M x 3F)
# + [1 x] A (4 x 3F), one block per TILE_POINTS points and F frames, Phi built a TILE_CENTRES slab at a time in
# shared memory and multiplied by cuBLASDx (wp.tile_matmul). Each kernel value is computed once per block and
# weights 3F output columns, which moves the work from the kernel values to the multiply-adds of a GEMM.
TILE_POINTS = 64
TILE_CENTRES = 32
TILE_BLOCK_DIM = 128


@wp.func
def _pair_distance(p: wp.vec4, c: wp.vec4):
    d = p - c
    return wp.sqrt(wp.dot(d, d))


@wp.func
def _phi_gaussian(r: float, e: float):
    s = e * r
    if s * s > NEGLIGIBLE:
        return 0.0
    return wp.exp(-s * s)


@wp.func
def _phi_paper(r: float, e: float):
    if e * r > NEGLIGIBLE:
        return 0.0
    return wp.exp(-e * r) * e * 0.3989422804014327


@wp.func
def _phi_thin_plate(r: float, e: float):
    if r > 1.0e-20:
        return r * r * wp.log(r)
    return 0.0


@wp.func
def _phi_linear(r: float, e: float):
    return -r


@wp.func
def _phi_cubic(r: float, e: float):
    return r * r * r


# by kernel id (the table at the top): the kernel value at distance r, shape parameter e, zero where negligible
_PHI_OF_KIND = (_phi_gaussian, _phi_paper, _phi_thin_plate, _phi_linear, _phi_cubic)
_PRODUCT_KERNELS = {}


# Each thread of the shared-centres evaluation takes SHARED_BLOCK points on a GPU and SHARED_BLOCK_CPU on a CPU: a
# centre's position, shape parameter and eight frames' weights are then loaded once for all of them (the fastest
# counts measured on an H100 and an H200, and on a 2-core CPU; benchmarks/bench_rbf.py)
SHARED_BLOCK = 2
SHARED_BLOCK_CPU = 4
_SHARED_KERNELS = {}


def shared_blocks(kind: int, block: int = SHARED_BLOCK, lips: bool = True, fast_math: bool = False):
    """The forward evaluation of maps that share their centres, ``block`` points a thread, for kernel id ``kind``
    (compile-time, so no per-term switch on the kernel): each kernel value is computed once and weights FRAME_BLOCK
    frames' coefficients. ``lips`` False for maps and points without lip coordinates (all zero), which leaves the
    fourth coordinate's two operations a pair out (the same floats: the distance adds 0 to a non-negative square);
    ``fast_math``: CUDA's approximate square root and exp, for measuring (the default keeps the floats of
    every other forward evaluation).

    Launch dim (B, ceil((last - first) / block)): out[8 b + r, i] = map_{8b+r}(points[i]) for the points
    first + block q .. first + block q + block - 1 below ``last``, the same arithmetic, term by term, as
    ``deform_shared_points`` (a negligible term adds zero instead of being skipped), so the same floats for any
    ``block``. points, point_lip (N,) (point_lip unread without lips), out (T, N).
    """
    key = (kind, block, bool(lips), bool(fast_math))
    if key in _SHARED_KERNELS:
        return _SHARED_KERNELS[key]
    phi_of = _PHI_OF_KIND[kind]
    rows = wp.types.matrix(shape=(block, 3), dtype=float)
    column = wp.types.vector(length=block, dtype=float)

    @wp.kernel(name=f"rbf_shared_blocks_k{kind}_b{block}{'' if lips else '_nolip'}{'_fast' if fast_math else ''}",
               module="unique", enable_backward=False, module_options={"fast_math": bool(fast_math)})
    def blocks(points: wp.array(dtype=wp.vec3), point_lip: wp.array(dtype=float), first: int, last: int,
               maps: SharedMaps, out: wp.array2d(dtype=wp.vec3)):
        b, q = wp.tid()
        p0 = first + q * block
        t = b * FRAME_BLOCK
        X = rows()
        lip_of = column()
        a0, a1, a2, a3, a4, a5, a6, a7 = rows(), rows(), rows(), rows(), rows(), rows(), rows(), rows()
        for k in range(block):
            x = points[wp.min(p0 + k, last - 1)]
            X[k] = x
            if wp.static(lips):
                lip_of[k] = point_lip[wp.min(p0 + k, last - 1)]
            a0[k] = _affine(maps, t, x)
            a1[k] = _affine(maps, t + 1, x)
            a2[k] = _affine(maps, t + 2, x)
            a3[k] = _affine(maps, t + 3, x)
            a4[k] = _affine(maps, t + 4, x)
            a5[k] = _affine(maps, t + 5, x)
            a6[k] = _affine(maps, t + 6, x)
            a7[k] = _affine(maps, t + 7, x)
        for j in range(maps.centres.shape[0]):
            c = maps.centres[j]
            cl = float(0.0)
            if wp.static(lips):
                cl = maps.centre_lip[j]
            e = maps.eps * maps.scales[j]
            w0 = maps.coeffs[j, t]
            w1 = maps.coeffs[j, t + 1]
            w2 = maps.coeffs[j, t + 2]
            w3 = maps.coeffs[j, t + 3]
            w4 = maps.coeffs[j, t + 4]
            w5 = maps.coeffs[j, t + 5]
            w6 = maps.coeffs[j, t + 6]
            w7 = maps.coeffs[j, t + 7]
            for k in range(block):
                d = wp.length_sq(X[k] - c)
                if wp.static(lips):
                    dl = lip_of[k] - cl
                    d = d + dl * dl
                phi = phi_of(wp.sqrt(d), e)
                a0[k] = a0[k] + phi * w0
                a1[k] = a1[k] + phi * w1
                a2[k] = a2[k] + phi * w2
                a3[k] = a3[k] + phi * w3
                a4[k] = a4[k] + phi * w4
                a5[k] = a5[k] + phi * w5
                a6[k] = a6[k] + phi * w6
                a7[k] = a7[k] + phi * w7
        for k in range(block):
            i = p0 + k
            if i < last:
                _store(maps, t, i, X[k], a0[k], out)
                _store(maps, t + 1, i, X[k], a1[k], out)
                _store(maps, t + 2, i, X[k], a2[k], out)
                _store(maps, t + 3, i, X[k], a3[k], out)
                _store(maps, t + 4, i, X[k], a4[k], out)
                _store(maps, t + 5, i, X[k], a5[k], out)
                _store(maps, t + 6, i, X[k], a6[k], out)
                _store(maps, t + 7, i, X[k], a7[k], out)

    _SHARED_KERNELS[key] = blocks
    return blocks




_FRAMED_KERNELS = {}


def framed_blocks(kind: int, block: int = FRAMED_BLOCK, lips: bool = True, fast_math: bool = True):
    """The framed evaluation for kernel id ``kind`` (compile-time, so no per-term switch on the kernel), ``block``
    points a thread; ``lips`` False for maps and points without lip coordinates (all zero), which leaves the fourth
    coordinate's two operations a pair out (the same floats: the distance adds 0 to a non-negative square).

    fast_math: on CUDA, the approximate square root, exp and log (a few units in the last place) in place of the
    correctly rounded ones; the kernel is bound by its instruction issue, and the rounded square root alone is
    several instructions a pair. The CPU build ignores it (the same floats as ``deform_framed_points`` there).

    Launch dim (ceil(P / block),): points block q .. block q + block - 1, each deformed by the map of its own
    frame, the same arithmetic, term by term, as ``deform_framed_points``; the points of one frame in a block load
    each centre once. points, point_frame, point_lip, out (P,) (point_lip unread without lips); maps an RBFMaps of
    this kind.
    """
    key = (kind, block, bool(lips), bool(fast_math))
    if key in _FRAMED_KERNELS:
        return _FRAMED_KERNELS[key]
    phi_of = _PHI_OF_KIND[kind]
    rows = wp.types.matrix(shape=(block, 3), dtype=float)
    column = wp.types.vector(length=block, dtype=float)

    @wp.func
    def term(x: wp.vec3, lip: float, c: centre_record, acc: wp.vec3):
        # rbf_map's step for one centre, its record loaded once for the block's points; a negligible term is zero
        d = wp.length_sq(x - wp.vec3(c[0], c[1], c[2]))
        if wp.static(lips):
            dl = lip - c[3]
            d = d + dl * dl
        return acc + phi_of(wp.sqrt(d), c[7]) * wp.vec3(c[4], c[5], c[6])

    @wp.kernel(name=f"rbf_framed_blocks_k{kind}_b{block}{'' if lips else '_nolip'}{'_fast' if fast_math else ''}",
               module="unique", enable_backward=False, module_options={"fast_math": bool(fast_math)})
    def blocks(points: wp.array(dtype=wp.vec3), point_frame: wp.array(dtype=wp.int32),
               point_lip: wp.array(dtype=float), maps: RBFMaps, out: wp.array(dtype=wp.vec3)):
        q = wp.tid()
        p0 = q * block
        n = points.shape[0]
        t = point_frame[p0]
        same = int(0)
        if p0 + block <= n:
            same = int(1)
            for k in range(1, block):
                if point_frame[p0 + k] != t:
                    same = 0
        if same == 0:
            for p in range(p0, wp.min(p0 + block, n)):
                lp = float(0.0)
                if wp.static(lips):
                    lp = point_lip[p]
                out[p] = rbf_map(maps, point_frame[p], points[p], lp)
            return
        X = rows()
        lip_of = column()
        acc = rows()
        b = maps.affine[t, 0]
        ax = maps.affine[t, 1]
        ay = maps.affine[t, 2]
        az = maps.affine[t, 3]
        for k in range(block):
            x = points[p0 + k]
            X[k] = x
            if wp.static(lips):
                lip_of[k] = point_lip[p0 + k]
            acc[k] = b + x[0] * ax + x[1] * ay + x[2] * az
        for j in range(maps.centres.shape[1]):
            c = maps.centres[t, j]
            for k in range(block):
                acc[k] = term(X[k], lip_of[k], c, acc[k])
        for k in range(block):
            y = acc[k]
            if maps.add_input != 0:
                y = y + X[k]
            out[p0 + k] = y

    _FRAMED_KERNELS[key] = blocks
    return blocks


def shared_centres_product(kind: int, frames: int, tile_points: int = TILE_POINTS, tile_centres: int = TILE_CENTRES,
                           tf32: bool = False):
    """The tiled forward kernel for kernel id ``kind``, ``frames`` frames a block, tiles of ``tile_points`` points
    and ``tile_centres`` centres (compile-time shapes); ``tf32``: the kernel values times the weights on Tensor
    Cores in TF32 (10-bit mantissas, float32 sums), for measuring; the default multiplies in float32.

    Launch tiled, dim (ceil(N / tile_points), B), block_dim TILE_BLOCK_DIM or any other, with
    ``points4`` (N, 1) vec4 (x, y, z, lip); ``aug`` (N, 4) float rows (1, x, y, z); ``centres4`` (Mp,) vec4 and
    ``eps`` (Mp,) per-centre shape parameters, Mp a multiple of tile_centres (padding: zero weights);
    ``weights`` (Mp, 3 B frames) float, column 3 (frames b + f) + k component k of frame (frames b + f)'s weight;
    ``affine`` (4, 3 B frames) float the same columns of the rows (b, a_x, a_y, a_z), the identity added in
    displacement mode; ``out`` (T, N, 3) float.
    """
    key = (kind, frames, tile_points, tile_centres, tf32)
    if key in _PRODUCT_KERNELS:
        return _PRODUCT_KERNELS[key]
    cols, tp, tm = 3 * frames, tile_points, tile_centres
    phi_of = _PHI_OF_KIND[kind]

    @wp.kernel(name=f"rbf_shared_centres_product_k{kind}_f{frames}_p{tp}_c{tm}{'_tf32' if tf32 else ''}", module="unique",
               enable_backward=False)
    def product(points4: wp.array2d(dtype=wp.vec4), aug: wp.array2d(dtype=float), centres4: wp.array(dtype=wp.vec4),
                eps: wp.array(dtype=float), weights: wp.array2d(dtype=float), affine: wp.array2d(dtype=float),
                out: wp.array3d(dtype=float)):
        i, b = wp.tid()
        p0 = i * tp
        p = wp.tile_broadcast(wp.tile_load(points4, shape=(tp, 1), offset=(p0, 0)),
                              shape=(tp, tm))
        acc = wp.tile_zeros(shape=(tp, cols), dtype=float)
        for m in range(centres4.shape[0] // tm):
            c = wp.tile_load(centres4, shape=tm, offset=m * tm)
            e = wp.tile_load(eps, shape=tm, offset=m * tm)
            r = wp.tile_map(_pair_distance, p, wp.tile_broadcast(c, shape=(tp, tm)))
            phi = wp.tile_map(phi_of, r, wp.tile_broadcast(e, shape=(tp, tm)))
            w = wp.tile_load(weights, shape=(tm, cols), offset=(m * tm, b * cols))
            if wp.static(tf32):
                wp.tile_matmul(phi, w, acc, precision="tf32")
            else:
                wp.tile_matmul(phi, w, acc)
        x = wp.tile_load(aug, shape=(tp, 4), offset=(p0, 0))
        a = wp.tile_load(affine, shape=(4, cols), offset=(0, b * cols))
        wp.tile_matmul(x, a, acc)
        for f in range(frames):
            t = b * frames + f
            if t < out.shape[0]:
                wp.tile_store(out[t], wp.tile_view(acc, offset=(0, 3 * f), shape=(tp, 3)), offset=(p0, 0))

    _PRODUCT_KERNELS[key] = product
    return product


@wp.kernel
def pack_points(points: wp.array(dtype=wp.vec3), point_lip: wp.array(dtype=float),
                points4: wp.array2d(dtype=wp.vec4), aug: wp.array2d(dtype=float)):
    """Launch dim (N,): points4[i, 0] = (x, y, z, lip) and aug[i] = (1, x, y, z), the product kernel's inputs."""
    i = wp.tid()
    x = points[i]
    points4[i, 0] = wp.vec4(x[0], x[1], x[2], point_lip[i])
    aug[i, 0] = 1.0
    aug[i, 1] = x[0]
    aug[i, 2] = x[1]
    aug[i, 3] = x[2]
