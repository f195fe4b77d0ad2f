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
        acc += rbf_phi(r, maps.kind, maps.eps * maps.scales[t, j]) * maps.coeffs[t, j]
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
