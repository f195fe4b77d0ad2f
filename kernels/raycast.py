"""Camera ray casting against triangle meshes, and point splatting into depth buffers.

Cameras use OpenCV's frame (see warpface/cameras.py): a pixel (u, v) looks along Rcw @ Kinv @ (u, v, 1) from C.
"""
import warp as wp

# forward code only: warpface differentiates nothing through these kernels, and without the adjoints each module
# compiles in about half the time and loads a smaller binary
wp.set_module_options({"enable_backward": False})


@wp.kernel
def cast_pixels(mesh: wp.uint64, Kinv: wp.mat33, Rcw: wp.mat33, C: wp.vec3, stride: int, u0: float, v0: float,
                max_t: float,
                depth: wp.array2d(dtype=wp.float32), face: wp.array2d(dtype=wp.int32),
                bary: wp.array2d(dtype=wp.vec2), normal: wp.array2d(dtype=wp.vec3), position: wp.array2d(dtype=wp.vec3)):
    """One thread per output pixel (row i, column j), sampling image pixel (u0 + j*stride, v0 + i*stride).

    depth: z along the optical axis (inf on a miss); face -1 on a miss; bary: the hit's (u, v) in Warp's
    mesh_eval_position convention; normal: the face normal turned towards the camera; position: the hit point.
    """
    i, j = wp.tid()
    u = u0 + float(j * stride)
    v = v0 + float(i * stride)
    dc = Kinv * wp.vec3(u, v, 1.0)
    dw = wp.normalize(Rcw * dc)
    q = wp.mesh_query_ray(mesh, C, dw, max_t)
    if q.result:
        n = q.normal
        if wp.dot(n, dw) > 0.0:
            n = -n
        # z-depth = t * (unit camera-frame direction).z
        depth[i, j] = q.t * wp.normalize(dc)[2]
        face[i, j] = q.face
        bary[i, j] = wp.vec2(q.u, q.v)
        normal[i, j] = n
        position[i, j] = C + q.t * dw
    else:
        depth[i, j] = wp.inf
        face[i, j] = -1
        bary[i, j] = wp.vec2(0.0, 0.0)
        normal[i, j] = wp.vec3(0.0, 0.0, 0.0)
        position[i, j] = wp.vec3(0.0, 0.0, 0.0)


@wp.kernel
def project_points(points: wp.array(dtype=wp.vec3), R: wp.mat33, t: wp.vec3, K: wp.mat33,
                   pixel: wp.array(dtype=wp.vec2), depth: wp.array(dtype=wp.float32)):
    """Pinhole projection (no distortion) of each point; depth <= 0 marks points behind the camera."""
    k = wp.tid()
    x = R * points[k] + t
    depth[k] = x[2]
    if x[2] > 0.0:
        p = K * (x / x[2])
        pixel[k] = wp.vec2(p[0], p[1])
    else:
        pixel[k] = wp.vec2(-1.0e9, -1.0e9)


@wp.kernel
def splat_depth(pixel: wp.array(dtype=wp.vec2), depth: wp.array(dtype=wp.float32), radius: int,
                zbuf: wp.array2d(dtype=wp.float32)):
    """Nearest depth of the points within ``radius`` pixels (a square footprint) of each pixel."""
    k = wp.tid()
    z = depth[k]
    if z <= 0.0:
        return
    H = zbuf.shape[0]
    W = zbuf.shape[1]
    cu = int(wp.round(pixel[k][0]))
    cv = int(wp.round(pixel[k][1]))
    for dv in range(-radius, radius + 1):
        for du in range(-radius, radius + 1):
            uu = cu + du
            vv = cv + dv
            if uu >= 0 and uu < W and vv >= 0 and vv < H:
                wp.atomic_min(zbuf, vv, uu, z)


@wp.kernel
def splat_value(pixel: wp.array(dtype=wp.vec2), depth: wp.array(dtype=wp.float32), value: wp.array(dtype=wp.float32),
                radius: int, tolerance: float, zbuf: wp.array2d(dtype=wp.float32),
                total: wp.array2d(dtype=wp.float32), weight: wp.array2d(dtype=wp.float32)):
    """Accumulate ``value`` of the points lying on the visible surface (within ``tolerance`` of the z-buffer)."""
    k = wp.tid()
    z = depth[k]
    if z <= 0.0:
        return
    H = zbuf.shape[0]
    W = zbuf.shape[1]
    pu = pixel[k][0]
    pv = pixel[k][1]
    cu = int(wp.round(pu))
    cv = int(wp.round(pv))
    r = float(radius) + 0.5
    for dv in range(-radius, radius + 1):
        for du in range(-radius, radius + 1):
            uu = cu + du
            vv = cv + dv
            if uu >= 0 and uu < W and vv >= 0 and vv < H:
                if z <= zbuf[vv, uu] + tolerance:
                    du2 = (float(uu) - pu) / r
                    dv2 = (float(vv) - pv) / r
                    w = wp.exp(-2.0 * (du2 * du2 + dv2 * dv2))
                    wp.atomic_add(total, vv, uu, w * value[k])
                    wp.atomic_add(weight, vv, uu, w)
