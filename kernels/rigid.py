"""Point-to-plane rigid alignment of one sample set onto many frames: the per-sample terms and the per-frame
Gauss-Newton normal equations of ``warpface.rigid.head_motion``, in float64.

Layout: F frames x n samples, flattened frame-major (row f * n + i).
"""
import warp as wp

# forward code only: warpface differentiates nothing through these kernels, and without the adjoints each module
# compiles in about half the time and loads a smaller binary
wp.set_module_options({"enable_backward": False})


@wp.kernel
def place_samples(
    samples: wp.array(dtype=wp.vec3d),
    rotation: wp.array(dtype=wp.mat33d),
    translation: wp.array(dtype=wp.vec3d),
    out_z: wp.array(dtype=wp.vec3d),
    out_query: wp.array(dtype=wp.vec3),
):
    """Launch dim (F, n): z = R_f s_i + t_f (float64), and the same point in float32 for the nearest-point search."""
    f, i = wp.tid()
    z = rotation[f] * samples[i] + translation[f]
    row = f * samples.shape[0] + i
    out_z[row] = z
    out_query[row] = wp.vec3(z)


@wp.kernel
def plane_residuals(
    z: wp.array(dtype=wp.vec3d),
    nearest: wp.array(dtype=wp.int32),
    targets: wp.array(dtype=wp.vec3),
    target_normals: wp.array(dtype=wp.vec3),
    out_residual: wp.array(dtype=wp.float64),
    out_distance: wp.array(dtype=wp.float64),
    out_normal: wp.array(dtype=wp.vec3d),
):
    """Launch dim (F * n,): each placed sample's signed distance along its nearest target's normal, its distance
    to that target, and the normal (float64). A sample with no nearest target (index -1: an empty frame) gets
    residual 0 at an infinite distance, which the caller's distance gate leaves out.
    """
    k = wp.tid()
    j = nearest[k]
    if j < 0:
        out_residual[k] = wp.float64(0.0)
        out_distance[k] = wp.float64(wp.inf)
        out_normal[k] = wp.vec3d(wp.float64(0.0))
        return
    nn = wp.vec3d(target_normals[j])
    e = z[k] - wp.vec3d(targets[j])
    out_residual[k] = wp.dot(e, nn)
    out_distance[k] = wp.length(e)
    out_normal[k] = nn


@wp.kernel
def plane_normal_equations(
    z: wp.array(dtype=wp.vec3d),
    normal: wp.array(dtype=wp.vec3d),
    residual: wp.array(dtype=wp.float64),
    weight: wp.array(dtype=wp.float64),
    samples: int,
    out: wp.array3d(dtype=wp.float64),
):
    """Launch dim (F, L): lane l's share (every L-th sample, from the l-th) of frame f's weighted normal equations
    of one Gauss-Newton step in (omega, tau), the rotation vector and translation increments: J_i = (z_i x n_i,
    n_i), out[f, l] = (J^T W J (36, row-major), J^T W r (6,)), summed in sample order; the caller sums the lanes.
    Samples of weight 0 are skipped.
    """
    f, lane = wp.tid()
    lanes = out.shape[1]
    a = wp.vector(length=6, dtype=wp.float64)
    m = wp.matrix(shape=(6, 6), dtype=wp.float64)
    for i in range(lane, samples, lanes):
        k = f * samples + i
        w = weight[k]
        if w == wp.float64(0.0):
            continue
        nn = normal[k]
        c = wp.cross(z[k], nn)
        jac = wp.vector(c[0], c[1], c[2], nn[0], nn[1], nn[2])
        m += w * wp.outer(jac, jac)
        a += (w * residual[k]) * jac
    for r in range(6):
        for c in range(6):
            out[f, lane, r * 6 + c] = m[r, c]
        out[f, lane, 36 + r] = a[r]
