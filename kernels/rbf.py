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


@wp.func
def rbf_sum(
    x: wp.vec3,
    t: int,
    centres: wp.array2d(dtype=wp.vec3),
    coeffs: wp.array2d(dtype=wp.vec3),
    affine: wp.array2d(dtype=wp.vec3),
    kind: int,
    eps: float,
    scales: wp.array2d(dtype=float),
    lip: float,
    centre_lip: wp.array2d(dtype=float),
):
    """The map of frame t at x, whose fourth coordinate (the lip coordinate) is ``lip`` (centres': centre_lip[t, j]; all 0 in 3-D)."""
    acc = affine[t, 0] + x[0] * affine[t, 1] + x[1] * affine[t, 2] + x[2] * affine[t, 3]
    m = centres.shape[1]
    for j in range(m):
        dl = lip - centre_lip[t, j]
        r = wp.sqrt(wp.length_sq(x - centres[t, j]) + dl * dl)
        acc += rbf_phi(r, kind, eps * scales[t, j]) * coeffs[t, j]
    return acc


@wp.kernel
def deform_shared_points(
    points: wp.array(dtype=wp.vec3),
    centres: wp.array2d(dtype=wp.vec3),
    coeffs: wp.array2d(dtype=wp.vec3),
    affine: wp.array2d(dtype=wp.vec3),
    kind: int,
    eps: float,
    scales: wp.array2d(dtype=float),
    point_lip: wp.array(dtype=float),
    centre_lip: wp.array2d(dtype=float),
    add_input: int,
    out: wp.array2d(dtype=wp.vec3),
):
    """Launch dim (T, N): out[t, i] = [points[i] +] rbf_t(points[i]).

    points/point_lip (N,), centres/coeffs/scales/centre_lip (T, M), affine (T, 4), out (T, N). Centre j of frame
    t has shape parameter eps * scales[t, j] (per-centre widths; all ones for one width); distances are taken
    with the fourth coordinates point_lip / centre_lip (warpface.lips; zeros for plain 3-D distances).
    """
    t, i = wp.tid()
    x = points[i]
    y = rbf_sum(x, t, centres, coeffs, affine, kind, eps, scales, point_lip[i], centre_lip)
    if add_input != 0:
        y = y + x
    out[t, i] = y


@wp.kernel
def deform_framed_points(
    points: wp.array(dtype=wp.vec3),
    point_frame: wp.array(dtype=wp.int32),
    centres: wp.array2d(dtype=wp.vec3),
    coeffs: wp.array2d(dtype=wp.vec3),
    affine: wp.array2d(dtype=wp.vec3),
    kind: int,
    eps: float,
    scales: wp.array2d(dtype=float),
    point_lip: wp.array(dtype=float),
    centre_lip: wp.array2d(dtype=float),
    add_input: int,
    out: wp.array(dtype=wp.vec3),
):
    """Launch dim (P,): each point is deformed by the RBF of its own frame ``point_frame[p]``.

    points, point_frame, point_lip, out (P,); centres/coeffs/scales/centre_lip (T, M); affine (T, 4).
    """
    p = wp.tid()
    x = points[p]
    t = point_frame[p]
    y = rbf_sum(x, t, centres, coeffs, affine, kind, eps, scales, point_lip[p], centre_lip)
    if add_input != 0:
        y = y + x
    out[p] = y
