"""Images of meshes and point clouds from calibrated cameras: Warp ray casting (meshes) and splatting (points).

Used by the virtual scanner (``warpface synth``), by the report's heat-map renders, and to give point-cloud captures
an image when a detector needs one. Distortion is ignored here: images are ideal pinhole renders with the camera's K.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .cameras import Camera
from .kernels import raycast as _k

__all__ = ["Hits", "MeshCaster", "shade", "texture_albedo", "splat", "visible_points", "bilinear", "point_lighting"]


@dataclass
class Hits:
    """Per-pixel ray hits of one camera, on an (h, w) grid of image pixels (stride s, from pixel 0).

    depth (h, w) float32 z along the optical axis, inf on a miss; face (h, w) int32 triangle, -1 on a miss;
    bary (h, w, 2) float32 in Warp's mesh convention (p = u*a + v*b + (1-u-v)*c); normal (h, w, 3) unit, facing the
    camera; position (h, w, 3) float32 world points; direction (h, w, 3) unit world ray directions.
    """

    depth: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    normal: np.ndarray
    position: np.ndarray
    direction: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(H, W) bool: the pixels whose ray hit the mesh."""
        return self.face >= 0


class MeshCaster:
    """Ray casting against one triangle mesh whose vertices may move (refit, not rebuild).

    vertices (V, 3) float32 stage units; triangles (F, 3) int.
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, *, device: str):
        self.device = device
        v = np.ascontiguousarray(vertices, np.float32).reshape(-1, 3)
        self._points = wp.array(v, dtype=wp.vec3, device=device)
        idx = wp.array(np.ascontiguousarray(triangles, np.int32).ravel(), dtype=wp.int32, device=device)
        self.mesh = wp.Mesh(points=self._points, indices=idx)
        self.triangles = np.asarray(triangles, np.int64).reshape(-1, 3)
        self.diagonal = float(np.linalg.norm(np.ptp(v, axis=0)))

    def update(self, vertices: np.ndarray):
        """New vertex positions (V, 3), same topology."""
        v = np.ascontiguousarray(vertices, np.float32).reshape(-1, 3)
        if v.shape != tuple(self._points.shape) + (3,):
            raise ValueError(f"MeshCaster.update: expected {self._points.shape[0]} vertices, got {len(v)}")
        self._points.assign(v)
        self.mesh.refit()
        self.diagonal = float(np.linalg.norm(np.ptp(v, axis=0)))

    def closest(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface point of each query (Q, 3): (face (Q,) int32, -1 if none; bary (Q, 2) float32)."""
        from .kernels import geometry as _g
        q = wp.array(np.ascontiguousarray(queries, np.float32).reshape(-1, 3), dtype=wp.vec3, device=self.device)
        face = wp.empty(q.shape[0], dtype=wp.int32, device=self.device)
        bary = wp.empty(q.shape[0], dtype=wp.vec2, device=self.device)
        wp.launch(_g.closest_on_mesh, dim=q.shape[0], inputs=[self.mesh.id, q, float(4.0 * self.diagonal + 1.0)],
                  outputs=[face, bary], device=self.device)
        return face.numpy(), bary.numpy()

    def cast(self, camera: Camera, *, stride: int = 1) -> Hits:
        """Cast one ray through every ``stride``-th pixel of ``camera``."""
        W, H = camera.image_size
        w, h = (W + stride - 1) // stride, (H + stride - 1) // stride
        d = self.device
        out = dict(depth=wp.empty((h, w), dtype=wp.float32, device=d), face=wp.empty((h, w), dtype=wp.int32, device=d),
                   bary=wp.empty((h, w), dtype=wp.vec2, device=d), normal=wp.empty((h, w), dtype=wp.vec3, device=d),
                   position=wp.empty((h, w), dtype=wp.vec3, device=d))
        Rcw = camera.R.T
        C = camera.centre
        max_t = float(np.linalg.norm(C) + 4.0 * self.diagonal + 1.0) * 4.0
        wp.launch(_k.cast_pixels, dim=(h, w),
                  inputs=[self.mesh.id, wp.mat33(*np.linalg.inv(camera.K).ravel()), wp.mat33(*Rcw.ravel()),
                          wp.vec3(*C), int(stride), 0.0, 0.0, max_t],
                  outputs=[out["depth"], out["face"], out["bary"], out["normal"], out["position"]], device=d)
        res = {k: v.numpy() for k, v in out.items()}
        jj, ii = np.meshgrid(np.arange(w) * stride, np.arange(h) * stride)
        _, dirs = camera.rays(np.stack([jj.ravel(), ii.ravel()], 1).astype(np.float64))
        return Hits(direction=dirs.reshape(h, w, 3).astype(np.float32), **res)


def shade(hits: Hits, *, albedo: np.ndarray | None = None, ambient: float = 0.12, background: int = 0) -> np.ndarray:
    """A grey Lambert image (h, w) uint8 lit from the camera. albedo: (h, w) in [0, 1] or None (0.8 everywhere)."""
    lam = np.clip(-(hits.normal * hits.direction).sum(-1), 0.0, 1.0)
    a = 0.8 if albedo is None else albedo
    img = 255.0 * a * (ambient + (1.0 - ambient) * lam)
    img = np.where(hits.hit, img, float(background))
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def texture_albedo(hits: Hits, uvs: np.ndarray, triangles: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """Albedo (h, w) float32 in [0, 1] of each hit pixel from a grey texture, for :func:`shade`; 0 on a miss.

    uvs (V, 2) per vertex of the cast mesh, in [0, 1] with v up (OBJ's convention); triangles (F, 3) the mesh's;
    texture (TH, TW) in [0, 1], looked up at the nearest texel.
    """
    hit = hits.hit
    f = np.where(hit, hits.face, 0)
    u, v = hits.bary[..., 0:1], hits.bary[..., 1:2]
    tri = np.asarray(triangles, np.int64)[f]
    uv = np.asarray(uvs, np.float64)
    at = u * uv[tri[..., 0]] + v * uv[tri[..., 1]] + (1.0 - u - v) * uv[tri[..., 2]]
    th, tw = texture.shape
    px = np.clip((at[..., 0] * (tw - 1)).astype(np.int64), 0, tw - 1)
    py = np.clip(((1.0 - at[..., 1]) * (th - 1)).astype(np.int64), 0, th - 1)
    return np.where(hit, texture[py, px], 0.0).astype(np.float32)


def bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear values (n,) float64 of an image (H, W) at pixel positions x, y (n,) (column, row; clamped to the
    image).
    """
    h, w = image.shape
    x = np.clip(np.asarray(x, np.float64), 0.0, w - 1)
    y = np.clip(np.asarray(y, np.float64), 0.0, h - 1)
    x0, y0 = np.minimum(x.astype(np.int64), w - 2), np.minimum(y.astype(np.int64), h - 2)
    fx, fy = x - x0, y - y0
    return ((1 - fy) * ((1 - fx) * image[y0, x0] + fx * image[y0, x0 + 1])
            + fy * ((1 - fx) * image[y0 + 1, x0] + fx * image[y0 + 1, x0 + 1]))


def point_lighting(points: np.ndarray, normals: np.ndarray, camera: Camera, *, cell: float,
                   centre: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Headlight Lambert term (n,) of points (n, 3) with PCA normals (n, 3) (no sign, so |n . d|), and the point
    spacing in pixels at ``centre`` (default: the points' mean), for choosing a splat size. cell: the points'
    PointIndex cell (3 spacings).
    """
    P = np.asarray(points, np.float64)
    d = P - camera.centre
    lam = np.abs((np.asarray(normals, np.float64) * d).sum(1)) / np.linalg.norm(d, axis=1)
    c = P.mean(0) if centre is None else np.asarray(centre, np.float64)
    return lam, (cell / 3.0) * camera.K[0, 0] / float(np.linalg.norm(camera.centre - c))


def _depth_buffer(points: np.ndarray, camera: Camera, radius: int, device: str):
    """Points (n, 3) projected by ``camera`` (pinhole): pixels (n,) vec2, depths (n,) float32, and the z-buffer
    (H, W) float32 of square splats of ``radius`` pixels (inf where nothing lands), on the device.
    """
    W, H = camera.image_size
    n = len(points)
    p = wp.array(np.ascontiguousarray(points, np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)
    pix = wp.empty(n, dtype=wp.vec2, device=device)
    z = wp.empty(n, dtype=wp.float32, device=device)
    wp.launch(_k.project_points, dim=n, inputs=[p, wp.mat33(*camera.R.ravel()), wp.vec3(*camera.t),
                                                wp.mat33(*camera.K.ravel())], outputs=[pix, z], device=device)
    zbuf = wp.full((H, W), value=np.inf, dtype=wp.float32, device=device)
    wp.launch(_k.splat_depth, dim=n, inputs=[pix, z, int(radius)], outputs=[zbuf], device=device)
    return pix, z, zbuf


def visible_points(points: np.ndarray, camera: Camera, *, device: str, radius: int = 1,
                   tolerance: float = 0.3) -> np.ndarray:
    """(n,) bool: which points (n, 3) ``camera`` sees, in front of it, inside its image and within ``tolerance``
    (stage units) of the front surface that the points' splats (``radius`` pixels) make (z-buffer visibility).
    """
    W, H = camera.image_size
    pix, z, zbuf = _depth_buffer(points, camera, radius, device)
    pix, z, zbuf = pix.numpy(), z.numpy(), zbuf.numpy()
    u, v = np.round(pix[:, 0]).astype(np.int64), np.round(pix[:, 1]).astype(np.int64)
    inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    front = np.full(len(z), np.inf, np.float32)
    front[inside] = zbuf[v[inside], u[inside]]
    return inside & (z <= front + tolerance)


def splat(points: np.ndarray, values: np.ndarray, camera: Camera, *, device: str, radius: int = 1,
          tolerance: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Render points (n, 3) carrying scalars ``values`` (n,) as seen by ``camera``, with z-buffer visibility.

    radius: splat half-size in pixels; tolerance: how far behind the front surface (stage units) a point still counts
    as visible. Returns (image (H, W) float32 with NaN where nothing lands, depth (H, W) float32, inf where empty).
    """
    W, H = camera.image_size
    n = len(points)
    val = wp.array(np.ascontiguousarray(values, np.float32).ravel(), dtype=wp.float32, device=device)
    pix, z, zbuf = _depth_buffer(points, camera, radius, device)
    total = wp.zeros((H, W), dtype=wp.float32, device=device)
    weight = wp.zeros((H, W), dtype=wp.float32, device=device)
    wp.launch(_k.splat_value, dim=n, inputs=[pix, z, val, int(radius), float(tolerance), zbuf],
              outputs=[total, weight], device=device)
    w = weight.numpy()
    with np.errstate(invalid="ignore", divide="ignore"):
        img = np.where(w > 1e-6, total.numpy() / w, np.nan).astype(np.float32)
    return img, zbuf.numpy()
