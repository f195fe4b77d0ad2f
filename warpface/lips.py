"""The mouth's slit, for deformations that let touching lips part.

At rest the upper and lower lips touch, so a Euclidean RBF gives both the same motion and leaves the inner lips
in the gap when the mouth opens. :class:`LipSplit` lifts every point into a fourth coordinate, ``lift`` times its
signed side of the slit (+1 above, -1 below, tapering to 0 at the mouth corners and away from the mouth):
distances across the slit grow by up to 2 ``lift`` while a Gaussian in four dimensions stays positive definite.

Landmark ids are the iBUG 68-point indices (chin 8, nose bridge 27, inner lip 60-67). Lengths in stage units.
"""
from __future__ import annotations

import numpy as np

__all__ = ["LipSplit"]

_NEEDED = (8, 27, 60, 61, 62, 63, 64, 65, 66, 67)


class LipSplit:
    """The slit of the reference frame's inner-lip landmarks.

    landmarks: (K, 3) reference-frame key points with ids (K,). lift: the fourth-coordinate scale; reach: the split
    fades out over 2.5 reach above and below the slit (along it, it tapers to 0 at the corners)."""

    def __init__(self, landmarks: np.ndarray, ids: np.ndarray, *, lift: float, reach: float):
        pos = {int(i): np.asarray(p, np.float64) for i, p in zip(ids, landmarks) if np.isfinite(p).all()}
        self.lift, self.reach = float(lift), float(reach)
        up = pos[27] - pos[8]
        self.up = up / np.linalg.norm(up)
        right = pos[64] - pos[60]
        right = right - self.up * (right @ self.up)
        self.half = np.linalg.norm(right) / 2
        self.right = right / np.linalg.norm(right)
        # the slit: the corners and the midpoints of facing inner-lip landmarks, left to right
        mid = np.array([pos[60], (pos[61] + pos[67]) / 2, (pos[62] + pos[66]) / 2, (pos[63] + pos[65]) / 2, pos[64]])
        self.centre = mid.mean(0)
        self.xs = (mid - self.centre) @ self.right
        self.hs = (mid - self.centre) @ self.up
        # how sharply the side flips across the slit: 3 % of the mouth's width (about 1.5 mm)
        self.soft = 0.03 * (2 * self.half)

    @classmethod
    def from_keypoints(cls, landmarks: np.ndarray, ids: np.ndarray, *, lift: float, reach: float) -> "LipSplit | None":
        """The split, or None when the landmarks it needs (iBUG ids 8, 27, 60-67) are not all there."""
        have = {int(i) for i, p in zip(ids, landmarks) if np.isfinite(p).all()}
        if lift <= 0 or not set(_NEEDED) <= have:
            return None
        return cls(landmarks, ids, lift=lift, reach=reach)

    def side(self, points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """(N,) float64 in [-1, 1]: +1 above the slit, -1 below, 0 far from the mouth; points (N, 3).

        normals: (N, 3) unit surface normals (a template mesh's), or None. Within about 3 mm of the slit the
        position does not say which lip a point belongs to (a fitted template's inner lips touch and cross), so
        there the normal decides: the upper lip's inner surface faces down, the lower lip's up."""
        d = np.asarray(points, np.float64) - self.centre
        u = d @ self.right
        h = d @ self.up - np.interp(u, self.xs, self.hs)
        # the lips part most at the middle and not at all at the corners, where they join: the split tapers like
        # the opening of an elliptical mouth, and fades away from the slit
        fade = np.sqrt(np.clip(1 - (u / self.half) ** 2, 0, 1)) * np.clip(1 - np.abs(h) / (2.5 * self.reach), 0, 1)
        s = np.tanh(h / self.soft)
        if normals is not None:
            n_up = np.asarray(normals, np.float64) @ self.up
            a = np.clip((2.4 * self.soft - np.abs(h)) / (0.7 * self.soft), 0, 1) * np.clip(np.abs(n_up) / 0.2, 0, 1)
            s = (1 - a) * s - a * np.sign(n_up)
        return s * fade

    def lifted(self, points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """(N,) float64: the fourth coordinate, lift * side (normals as in :meth:`side`)."""
        return self.lift * self.side(points, normals)
