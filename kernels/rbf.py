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
