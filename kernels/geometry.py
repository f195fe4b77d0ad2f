"""Mesh geometry on time-sampled points."""
import warp as wp

# forward code only: warpface differentiates nothing through these kernels, and without the adjoints each module
# compiles in about half the time and loads a smaller binary
wp.set_module_options({"enable_backward": False})


@wp.kernel
def vertex_normals(
    points: wp.array2d(dtype=wp.vec3),
    tris: wp.array(dtype=wp.vec3i),
    inc_start: wp.array(dtype=wp.int32),
    inc_tri: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=wp.vec3),
):
    """Launch dim (T, N): the sum of the area-weighted normals of the triangles around each vertex, in the fixed
    order of its incidence list (inc_tri[inc_start[i]:inc_start[i + 1]]), not atomics, so every run and device
    gives the same bits. points/out (T, N).
    """
    t, i = wp.tid()
    n = wp.vec3(0.0)
    for k in range(inc_start[i], inc_start[i + 1]):
        tri = tris[inc_tri[k]]
        a = points[t, tri[0]]
        n += wp.cross(points[t, tri[1]] - a, points[t, tri[2]] - a)
    out[t, i] = n


@wp.kernel
def normalize_vec3(v: wp.array2d(dtype=wp.vec3)):
    """Launch dim (T, N): unit-length in place; zero vectors stay zero."""
    t, i = wp.tid()
    x = v[t, i]
    n = wp.length(x)
    if n > 0.0:
        v[t, i] = x / n


@wp.kernel
def closest_on_mesh(mesh: wp.uint64, queries: wp.array(dtype=wp.vec3), max_dist: float,
                    face: wp.array(dtype=wp.int32), bary: wp.array(dtype=wp.vec2)):
    """Launch dim (Q,): the closest point of the mesh to each query, as its triangle and barycentrics (Warp's
    convention, p = u*a + v*b + (1-u-v)*c); face -1 when nothing lies within max_dist.
    """
    i = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, queries[i], max_dist)
    if q.result:
        face[i] = q.face
        bary[i] = wp.vec2(q.u, q.v)
    else:
        face[i] = -1
        bary[i] = wp.vec2(0.0, 0.0)


@wp.kernel
def frame_sums(values: wp.array(dtype=float), count: int, out: wp.array3d(dtype=wp.float64)):
    """Launch dim (F, L): lane l of frame f sums values[f * count + i] and their squares in float64 over every L-th
    i from l, into out[f, l] = (sum, sum of squares); a fixed split, so the caller's sum over lanes is the same on
    every run and device. values (F * count,).
    """
    f, lane = wp.tid()
    s = wp.float64(0.0)
    ss = wp.float64(0.0)
    for i in range(lane, count, out.shape[1]):
        x = wp.float64(values[f * count + i])
        s += x
        ss += x * x
    out[f, lane, 0] = s
    out[f, lane, 1] = ss


@wp.kernel
def gather_frame_points(
    points: wp.array2d(dtype=wp.vec3),
    frames: wp.array(dtype=wp.int32),
    picked: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=wp.vec3),
):
    """Launch dim (F, K): out[f, k] = points[frames[f], picked[k]]; points (T, N), frames (F,), picked (K,)."""
    f, k = wp.tid()
    out[f, k] = points[frames[f], picked[k]]
