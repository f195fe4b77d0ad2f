"""Mesh geometry on time-sampled points."""
import warp as wp


@wp.kernel
def accumulate_vertex_normals(
    points: wp.array2d(dtype=wp.vec3),
    tris: wp.array(dtype=wp.vec3i),
    out: wp.array2d(dtype=wp.vec3),
):
    """Launch dim (T, F): add each triangle's area-weighted normal to its three vertices. points/out (T, N)."""
    t, f = wp.tid()
    tri = tris[f]
    a = points[t, tri[0]]
    n = wp.cross(points[t, tri[1]] - a, points[t, tri[2]] - a)
    wp.atomic_add(out, t, tri[0], n)
    wp.atomic_add(out, t, tri[1], n)
    wp.atomic_add(out, t, tri[2], n)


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
    convention, p = u*a + v*b + (1-u-v)*c); face -1 when nothing lies within max_dist."""
    i = wp.tid()
    q = wp.mesh_query_point_no_sign(mesh, queries[i], max_dist)
    if q.result:
        face[i] = q.face
        bary[i] = wp.vec2(q.u, q.v)
    else:
        face[i] = -1
        bary[i] = wp.vec2(0.0, 0.0)
