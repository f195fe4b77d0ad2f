"""Each scan point's colour from the capture's camera images, for a capture whose point clouds carry none: the
registration's colour term then has the skin's texture to hold the key points by (warpface.registration).
"""
from __future__ import annotations

import numpy as np

from .capture import Capture
from .errors import WarpfaceError

__all__ = ["colours_from_images"]


def colours_from_images(capture: Capture, *, device: str) -> list:
    """T arrays (n_t,) float32: each scan point's luminance in the capture's images, in [0, 1].

    In each frame every view with an image sees the points its z-buffer leaves in front (splats of about the point
    spacing, within two spacings of the front surface); a point's colour is the mean of its visible views' pixels
    (bilinear, through the cameras' distortion), each weighed by cos^2 of the angle between its ray and the point's
    normal (a grazing view smears the skin over pixels). A point no view sees gets its frame's median.
    Raises WarpfaceError when the capture has no views with images.
    """
    from .nearest import PointIndex
    from .render import bilinear, point_lighting, visible_points
    views = [v for v in capture.views if any(p is not None for p in v.images) or v.image_arrays is not None]
    if not views:
        raise WarpfaceError(f"{capture.path}: the colours from images need cameras with warpface:image; found none")
    out = []
    for t, scan in enumerate(capture.scans):
        P = np.asarray(scan, np.float64)
        if len(P) == 0:
            out.append(np.zeros(0, np.float32))
            continue
        index = PointIndex(P, device=device)
        normals = index.normals().numpy()
        total, weight = np.zeros(len(P)), np.zeros(len(P))
        for v in views:
            try:
                img = v.image(t)
            except FileNotFoundError as e:
                raise WarpfaceError(f"{capture.path}: the image {e} of view {v.name} at frame {t} cannot be read") \
                    from None
            if img is None:
                continue
            cam = v.cameras[t]
            cos, spacing_px = point_lighting(P, normals, cam, cell=index.cell)
            seen = visible_points(P, cam, device=device, radius=int(np.clip(np.floor(0.6 * spacing_px), 1, 4)),
                                  tolerance=2.0 * index.cell / 3.0)
            uv, _ = cam.project(P)
            h, w = img.shape
            seen &= np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & \
                (uv[:, 1] <= h - 1)
            val = bilinear(img.astype(np.float64) / 255.0, uv[:, 0], uv[:, 1])
            wv = np.where(seen, cos * cos, 0.0)
            total += wv * val
            weight += wv
        seen_any = weight > 0
        lum = np.full(len(P), np.median(total[seen_any] / weight[seen_any]) if seen_any.any() else 0.0)
        lum[seen_any] = total[seen_any] / weight[seen_any]
        out.append(lum.astype(np.float32))
    return out
