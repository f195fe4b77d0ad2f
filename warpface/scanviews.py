"""Renders of a capture's own scan, for captures with neither key points nor images: the landmark detectors then
see the scan as a camera would (``warpface usd --scan-views N``), in its own colours where it carries them.
"""
from __future__ import annotations

import numpy as np

from .capture import Capture

__all__ = ["scan_views"]


def scan_views(capture: Capture, *, cameras: int = 3, spread_deg: float = 30.0, image_size=(512, 512),
               forward=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0), device: str = "cpu", colours: bool = True,
               frames=None) -> list:
    """Views of the scan itself, for captures with neither key points nor images: each frame's points are splatted
    into ``cameras`` virtual cameras (an arc of +-``spread_deg`` around ``forward``, the direction the face looks) and
    shaded by their normals. A scan with colours (``capture.colours``) is rendered in them unless ``colours`` is
    off, lit the same way, so the detectors see the skin, brows, lids and lips as a camera would; without them, a
    grey render of its shape. frames: the frame indices to render (default all; the others' images are None).

    Returns V :class:`warpface.cameras.View` with in-memory images (H, W) uint8.
    """
    from .cameras import View, camera_rig, frame_points
    from .nearest import PointIndex
    from .render import point_lighting, splat
    centre, radius = frame_points(capture.scans[capture.reference], forward, up, percentile=2.0)
    fwd, upv = np.asarray(forward, np.float64), np.asarray(up, np.float64)
    yaws = np.linspace(-spread_deg, spread_deg, cameras) if cameras > 1 else np.zeros(1)
    rig = camera_rig(centre, radius, 4.0 * radius, yaws_deg=tuple(yaws), image_size=image_size, up=upv, forward=fwd,
                     fill=0.95)
    import cv2
    images = [[None] * capture.frames for _ in rig]
    for t in range(capture.frames) if frames is None else frames:
        P = np.asarray(capture.scans[t], np.float64)
        idx = PointIndex(P, device=device)
        n = idx.normals().numpy()
        albedo = _albedo(capture.colours[t]) if colours and capture.colours is not None else 1.0
        for v, cam in enumerate(rig):
            lam, spacing_px = point_lighting(P, n, cam, cell=idx.cell, centre=centre)
            # a splat a little under the point spacing, then the remaining pinholes filled from their neighbours
            r = int(np.clip(np.floor(0.6 * spacing_px), 1, 4))
            img, _ = splat(P, albedo * (0.12 + 0.88 * lam), cam, device=device, radius=r, tolerance=2.0 * idx.cell)
            w = np.isfinite(img).astype(np.float32)
            val = np.nan_to_num(img, nan=0.0).astype(np.float32)
            sig = max(1.0, spacing_px)
            wb = cv2.GaussianBlur(w, (0, 0), sig)
            vb = cv2.GaussianBlur(val * w, (0, 0), sig)
            fill = np.where(w > 0, val, np.where(wb > 0.25, vb / np.maximum(wb, 1e-6), 0.0))
            images[v][t] = cv2.medianBlur(np.clip(fill * 0.8 * 255.0, 0, 255).astype(np.uint8), 3)
    return [View(name=f"render{v}", prim="", cameras=[cam] * capture.frames, images=[None] * capture.frames,
                 image_arrays=images[v]) for v, cam in enumerate(rig)]


def _albedo(colours: np.ndarray) -> np.ndarray:
    """Each point's reflectance (n,) float32 from its luminance (n,): scaled so the bright skin (the 95th percentile)
    is 1, whatever the capture's exposure, and non-finite colours taken as that skin's.
    """
    c = np.asarray(colours, np.float32)
    ok = np.isfinite(c)
    top = float(np.percentile(c[ok], 95)) if ok.any() else 1.0
    if top <= 0:
        return np.ones_like(c)
    return np.clip(np.where(ok, c / top, 1.0), 0.0, 1.25).astype(np.float32)
