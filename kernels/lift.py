"""Lifting image landmarks onto a scanned point cloud: for each landmark pixel, the visible surface along its ray.

The scan's points are projected into the image first (raycast.project_points) and put in a hash grid over
(u, v, 0), so a landmark's query visits only the points that land near it in the image.
"""
import warp as wp

# forward code only: warpface differentiates nothing through these kernels, and without the adjoints each module
# compiles in about half the time and loads a smaller binary
wp.set_module_options({"enable_backward": False})


@wp.func
def _min_depth(grid: wp.uint64, pixel3: wp.array(dtype=wp.vec3), depth: wp.array(dtype=wp.float32), q3: wp.vec3,
               reach: float):
    z = float(1.0e30)
    query = wp.hash_grid_query(grid, q3, reach)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if depth[j] > 0.0:
            if wp.length(pixel3[j] - q3) < reach:
                z = wp.min(z, depth[j])
    return z


@wp.func
def _nearest_in_band(grid: wp.uint64, pixel3: wp.array(dtype=wp.vec3), depth: wp.array(dtype=wp.float32), q3: wp.vec3,
                     reach: float, zmax: float):
    d = reach
    query = wp.hash_grid_query(grid, q3, reach)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if depth[j] > 0.0 and depth[j] <= zmax:
            d = wp.min(d, wp.length(pixel3[j] - q3))
    return d


@wp.kernel
def lift_pixels(grid: wp.uint64, pixel3: wp.array(dtype=wp.vec3), depth: wp.array(dtype=wp.float32),
                points: wp.array(dtype=wp.vec3), targets: wp.array(dtype=wp.vec2),
                radius: float, search: float, edge: float, tolerance: float, jump: float,
                out_depth: wp.array(dtype=wp.float32), out_point: wp.array(dtype=wp.vec3),
                out_gap: wp.array(dtype=wp.float32), out_behind: wp.array(dtype=wp.float32)):
    """One thread per landmark pixel.

    radius: the footprint (px) within which points count as on the ray; search: how far (px) to look for the
    surface when nothing lies on the ray (past a silhouette); edge: the window (px) in which a surface more than
    ``jump`` (stage units) in front of the ray's hit means the ray slipped past an edge (between parted lips) and the
    landmark belongs on that nearer edge; tolerance: the depth band (stage units) that counts as one surface.

    out_depth: weighted z of the chosen surface, -1 when nothing lies within ``search``; out_point: the weighted mean
    of its points; out_gap: the image distance (px) from the pixel to that surface (> radius: snapped, not on the
    ray); out_behind: the fraction of near points behind the chosen surface (high at silhouettes and edges).
    """
    l = wp.tid()
    c = targets[l]
    q3 = wp.vec3(c[0], c[1], 0.0)
    dmin = _nearest_in_band(grid, pixel3, depth, q3, search, 1.0e30)
    if dmin >= search:
        out_depth[l] = -1.0
        out_point[l] = wp.vec3(0.0, 0.0, 0.0)
        out_gap[l] = search
        out_behind[l] = 0.0
        return
    reach = wp.max(radius, dmin + radius)
    zmin = _min_depth(grid, pixel3, depth, q3, reach)
    wide = wp.max(edge, reach)
    zedge = _min_depth(grid, pixel3, depth, q3, wide)
    if zedge < zmin - jump:
        # the ray slipped past a nearer edge: take that surface, measured from its nearest point in the image
        zmin = zedge
        dmin = _nearest_in_band(grid, pixel3, depth, q3, wide, zedge + tolerance)
        reach = dmin + radius
    sw = float(0.0)
    sz = float(0.0)
    sp = wp.vec3(0.0, 0.0, 0.0)
    near = float(0.0)
    behind = float(0.0)
    query = wp.hash_grid_query(grid, q3, reach)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if depth[j] > 0.0:
            d = wp.length(pixel3[j] - q3)
            if d < reach:
                near += 1.0
                if depth[j] <= zmin + tolerance:
                    x = (d - dmin) / radius
                    w = wp.exp(-0.5 * x * x)
                    sw += w
                    sz += w * depth[j]
                    sp += w * points[j]
                else:
                    behind += 1.0
    out_depth[l] = sz / sw
    out_point[l] = sp / sw
    out_gap[l] = dmin
    out_behind[l] = behind / near
