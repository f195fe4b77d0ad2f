"""Optical-flow stabilisation of 2-D landmark tracks between frames (pyramidal Lucas-Kanade, OpenCV).

Shapes: T frames, L landmarks; pixels (x right, y down).
"""
from __future__ import annotations

import numpy as np

__all__ = ["refine_with_flow"]


def refine_with_flow(images: list, pixels: np.ndarray, *, weight: float, max_error_px: float) -> np.ndarray:
    """Blend each frame's detections (T, L, 2) with the previous frame's refined points carried by pyramidal
    Lucas-Kanade flow. images: T greyscale images (H, W) uint8 or None; weight: of the flowed position against
    the detection; max_error_px: forward-backward error above which the flow is not trusted.
    """
    import cv2
    out = pixels.copy()
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    for t in range(1, len(images)):
        prev, cur = images[t - 1], images[t]
        p0 = out[t - 1]
        ok0 = np.isfinite(p0).all(1)
        if prev is None or cur is None or not ok0.any() or prev.shape != cur.shape:
            continue
        q = p0[ok0].astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, q, None, **lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, None, **lk)
        fb = np.linalg.norm(back.reshape(-1, 2) - q.reshape(-1, 2), axis=1)
        good = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < max_error_px)
        flowed = np.full_like(p0, np.nan)
        flowed[np.flatnonzero(ok0)[good]] = p1.reshape(-1, 2)[good]
        det = pixels[t]
        has_det, has_flow = np.isfinite(det).all(1), np.isfinite(flowed).all(1)
        both = has_det & has_flow
        w = float(weight)
        out[t, both] = (det[both] + w * flowed[both]) / (1.0 + w)
        # a flowed point without a detection is not used: flow alone drifts
    return out
