"""Colour flow on the scan surface: each tracked point's colour and its gradient along the skin, read from the
scan's points, and one Gauss-Newton step of a Lucas-Kanade flow that slides the point until the pattern around it
matches its reference frame's (warpface.surface_flow).

Shapes: F frames of a chunk, V tracked points, flattened frame by frame (F * V,); scan points (P,) of a grouped
hash grid whose groups are the chunk's frames.
"""
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def tangent_basis(n: wp.vec3):
    """Two unit vectors (e1, e2) that make a right-handed frame with the unit normal n."""
    a = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(n[0]) > 0.9:
        a = wp.vec3(0.0, 1.0, 0.0)
    e1 = wp.normalize(wp.cross(n, a))
    return e1, wp.cross(n, e1)


@wp.kernel
def colour_at(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    colours: wp.array(dtype=float),
    normals: wp.array(dtype=wp.vec3),
    queries: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    gain: wp.array(dtype=float),
    blur: float,
    radius: float,
    order: wp.array(dtype=wp.int32),
    first: int,
    out_value: wp.array(dtype=float),
    out_gradient: wp.array(dtype=wp.vec3),
    out_normal: wp.array(dtype=wp.vec3),
    out_variance: wp.array(dtype=wp.vec2),
):
    """Launch dim (Q,): the scan's colour at each query and its gradient along the surface (per unit length), from
    a linear fit c = a + g . o over the scan points within radius in its group, weighed exp(-(|o| / blur)^2); the
    tangent plane is that of the nearest of them (out_normal). gain (F,): each frame's exposure, which the colours
    are divided by. out_variance: the variance of the value and of each gradient component, from the fit's
    residuals (the scan's noise and the pattern finer than the blur: what another sampling of the same skin would
    read differently); (-1, 0) where no scan point lies within radius (the value and gradient are then 0).
    Thread t reads query order[first + t]: in the queries' spatial order neighbouring threads walk the same cells.
    """
    i = order[first + wp.tid()]
    x = queries[i]
    q = wp.hash_grid_query(grid, x, radius, groups[i])
    j = int(0)
    inv = 1.0 / (blur * blur)
    best = radius * radius
    near = int(-1)
    s0 = float(0.0)
    sq = float(0.0)
    s1 = wp.vec3(0.0)
    s2 = wp.mat33(0.0)
    c0 = float(0.0)
    cc = float(0.0)
    c1 = wp.vec3(0.0)
    while wp.hash_grid_query_next(q, j):
        o = points[j] - x
        d2 = wp.dot(o, o)
        if d2 <= radius * radius:
            if d2 < best:
                best = d2
                near = j
            w = wp.exp(-d2 * inv)
            c = colours[j]
            s0 += w
            sq += w * w
            s1 += w * o
            s2 += w * wp.outer(o, o)
            c0 += w * c
            cc += w * c * c
            c1 += (w * c) * o
    value = float(0.0)
    grad = wp.vec3(0.0)
    nrm = wp.vec3(0.0, 0.0, 1.0)
    var = wp.vec2(-1.0, 0.0)
    if near >= 0:
        nrm = normals[near]
        e1, e2 = tangent_basis(nrm)
        # the 2-D fit in the tangent plane: unknowns (a, g1, g2); a small ridge keeps a line of points solvable
        ridge = 1.0e-3 * s0 * blur * blur
        m = wp.mat33(s0, wp.dot(s1, e1), wp.dot(s1, e2),
                     wp.dot(s1, e1), wp.dot(e1, s2 * e1) + ridge, wp.dot(e1, s2 * e2),
                     wp.dot(s1, e2), wp.dot(e1, s2 * e2), wp.dot(e2, s2 * e2) + ridge)
        rhs = wp.vec3(c0, wp.dot(c1, e1), wp.dot(c1, e2))
        minv = wp.inverse(m)
        sol = minv * rhs
        # the weighted residual sum of squares, expanded in the moments; the fit's covariance is about
        # residual variance x (sum w^2 / sum w) x M^-1 (weighted least squares with equal noise per point)
        rss = wp.max(cc - 2.0 * wp.dot(sol, rhs) + wp.dot(sol, m * sol), 0.0)
        g = gain[groups[i]]
        scale = (rss / s0) * (sq / s0) / (g * g)
        value = sol[0] / g
        grad = (sol[1] * e1 + sol[2] * e2) / g
        var = wp.vec2(scale * minv[0, 0], scale * 0.5 * (minv[1, 1] + minv[2, 2]))
    out_value[i] = value
    out_gradient[i] = grad
    out_normal[i] = nrm
    out_variance[i] = var


@wp.kernel
def flow_step(
    window_index: wp.array(dtype=wp.int32),
    window_start: wp.array(dtype=wp.int32),
    reference: wp.array(dtype=wp.vec3),
    ref_value: wp.array(dtype=float),
    ref_variance: wp.array(dtype=wp.vec2),
    value: wp.array(dtype=float),
    gradient: wp.array(dtype=wp.vec3),
    normal: wp.array(dtype=wp.vec3),
    variance: wp.array(dtype=wp.vec2),
    positions: wp.array(dtype=wp.vec3),
    start: wp.array(dtype=wp.vec3),
    count: int,
    skip_frame: int,
    window: float,
    noise: wp.array(dtype=float),
    prior: float,
    max_step: float,
    order: wp.array(dtype=wp.int32),
    first: int,
    out: wp.array(dtype=wp.vec3),
):
    """Launch dim (F * V,): one Gauss-Newton step of point v in frame f (i = f * V + v, V = count) along its tangent
    plane. Its reference neighbours k (window_index[window_start[v]: window_start[v + 1]], weighed
    w_k = exp(-(|reference[k] - reference[v]| / window)^2)) each ask that the colour at k's position in frame f,
    moved by the step u, be k's reference colour plus an offset delta shared by the window (a change of light).
    The step minimises this cost.

        sum_k w_k (value_k - ref_value_k + gs_k . u + delta)^2 / var_k / sum_k w_k
            + prior * |x + u - start|^2 + delta^2 * sum_k (w_k / var_k) / sum_k w_k

    var_k: the two reads' variance (times noise[f], the frame's ratio of the reads' actual disagreement to the
    variance their fits predict); gs_k: k's gradient shrunk by its own signal-to-noise ratio
    |g|^2 / (|g|^2 + 2 var_g), so that plain skin, whose gradient is noise, pulls nothing. The window's reads
    share their errors (the skin's stretch and the light change them together), so the window counts as one
    read: its sum is normalised by its weight. prior (1 / length^2) holds each point near where
    the key points put it (``start``). The step is at most max_step long; frame skip_frame (the reference, -1 for
    none) and points whose colour could not be read stay. Thread t steps point order[first + t] (spatial order).
    """
    i = order[first + wp.tid()]
    f = i / count
    v = i - f * count
    x = positions[i]
    if f == skip_frame or variance[i][0] < 0.0:
        out[i] = x
        return
    e1, e2 = tangent_basis(normal[i])
    nf = noise[f]
    inv = 1.0 / (window * window)
    p = reference[v]
    h = wp.mat33(0.0)
    b = wp.vec3(0.0)
    sw = float(0.0)
    for e in range(window_start[v], window_start[v + 1]):
        k = window_index[e]
        kk = f * count + k
        vk = variance[kk]
        vr = ref_variance[k]
        if vk[0] >= 0.0 and vr[0] >= 0.0:
            d = reference[k] - p
            w = wp.exp(-wp.dot(d, d) * inv)
            sw += w
            g = gradient[kk]
            g2 = wp.dot(g, g)
            shrink = g2 / (g2 + 2.0 * nf * (vk[1] + vr[1]) + 1.0e-30)
            wv = w / (nf * (vk[0] + vr[0]) + 1.0e-12)
            jac = wp.vec3(shrink * wp.dot(g, e1), shrink * wp.dot(g, e2), 1.0)
            h += wv * wp.outer(jac, jac)
            b += (wv * (value[kk] - ref_value[k])) * jac
    if sw <= 0.0:
        out[i] = x
        return
    c = 1.0 / sw
    h = c * h
    b = c * b
    off = x - start[i]
    h += wp.mat33(prior, 0.0, 0.0, 0.0, prior, 0.0, 0.0, 0.0, h[2, 2])
    b += wp.vec3(prior * wp.dot(off, e1), prior * wp.dot(off, e2), 0.0)
    u = -(wp.inverse(h) * b)
    step = u[0] * e1 + u[1] * e2
    n = wp.length(step)
    if n > max_step:
        step = step * (max_step / n)
    out[i] = x + step


@wp.kernel
def noise_terms(
    value: wp.array(dtype=float),
    variance: wp.array(dtype=wp.vec2),
    ref_value: wp.array(dtype=float),
    ref_variance: wp.array(dtype=wp.vec2),
    count: int,
    out_difference: wp.array(dtype=float),
    out_predicted: wp.array(dtype=float),
    out_readable: wp.array(dtype=wp.int32),
):
    """Launch dim (F * V,): each read's squared difference from its reference read and the two reads' summed
    variance, for the per-frame medians of the reads' noise (+inf where either read failed, so that a sort puts
    it last); out_readable (F,) counts each frame's readable pairs (zeroed by the caller).
    """
    i = wp.tid()
    v = i % count
    d = wp.inf
    p = wp.inf
    if variance[i][0] >= 0.0 and ref_variance[v][0] >= 0.0:
        e = value[i] - ref_value[v]
        d = e * e
        p = variance[i][0] + ref_variance[v][0]
        wp.atomic_add(out_readable, i // count, 1)
    out_difference[i] = d
    out_predicted[i] = p


@wp.kernel
def frame_middles(
    difference: wp.array(dtype=float),
    predicted: wp.array(dtype=float),
    readable: wp.array(dtype=wp.int32),
    count: int,
    out: wp.array2d(dtype=float),
):
    """Launch dim (F,): the two middle values (the same one for an odd count) of each frame's sorted readable
    differences and predictions (``noise_terms``, each frame's V sorted), as (F, 4): a median is their mean.
    """
    f = wp.tid()
    n = readable[f]
    if n > 0:
        lo = f * count + (n - 1) // 2
        hi = f * count + n // 2
        out[f, 0] = difference[lo]
        out[f, 1] = difference[hi]
        out[f, 2] = predicted[lo]
        out[f, 3] = predicted[hi]
