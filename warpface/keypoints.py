"""The key-point set of a tracking run: reference positions, per-frame positions and provenance."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from . import ibug

__all__ = ["KeyPointSet"]


@dataclass
class KeyPointSet:
    """M key points over T frames.

    ref: (M, 3) positions in the reference frame (K^0). frames: (T, M, 3) positions K^t (NaN where missing).
    valid: (T, M) bool, used in that frame's fit. ids: (M,) int64. origin: M strings 'landmark' or 'added'.
    ibug: whether the landmark ids may be read as the iBUG 68-point numbering (warpface.ibug); False for a
    capture whose landmarks follow another scheme or carry no ids (then the anatomical rules are off).
    """

    ref: np.ndarray
    frames: np.ndarray
    valid: np.ndarray
    ids: np.ndarray
    origin: list
    ibug: bool = True

    @classmethod
    def from_landmarks(cls, keypoints: np.ndarray, ids: np.ndarray, reference: int, *, ibug: bool = True
                       ) -> KeyPointSet:
        """Keypoints (T, K, 3) with NaN for missing; key points missing at the reference frame are dropped."""
        ok_ref = np.isfinite(keypoints[reference]).all(1)
        kp = keypoints[:, ok_ref].astype(np.float64)
        valid = np.isfinite(kp).all(-1)
        return cls(kp[reference].copy(), kp, valid, np.asarray(ids)[ok_ref].astype(np.int64),
                   ["landmark"] * int(ok_ref.sum()), ibug)

    @property
    def count(self) -> int:
        """M, the number of key points."""
        return len(self.ref)

    def is_landmark(self) -> np.ndarray:
        """(M,) bool: the input landmarks (the others were added by key-point insertion)."""
        return np.array([o == "landmark" for o in self.origin], bool)

    def has_contour(self, least: int = 9) -> bool:
        """Whether at least ``least`` iBUG jaw-contour landmarks are here (:func:`warpface.ibug.has_contour`)."""
        return self.ibug and ibug.has_contour(self.ids, self.is_landmark(), least)

    def width_scale(self, contour: float, brow: float) -> np.ndarray | None:
        """(M,) kernel-width multipliers at the jaw contour and brows (:func:`warpface.ibug.width_scale`)."""
        return ibug.width_scale(self.ids, self.is_landmark(), contour, brow) if self.ibug else None

    def extend(self, ref: np.ndarray, frames: np.ndarray, valid: np.ndarray) -> KeyPointSet:
        """A new set with key points appended (origin 'added', fresh ids above the current maximum)."""
        n = len(ref)
        start = int(self.ids.max()) + 1 if self.count else 0
        return dataclasses.replace(self, ref=np.concatenate([self.ref, ref]),
                                   frames=np.concatenate([self.frames, frames], axis=1),
                                   valid=np.concatenate([self.valid, valid], axis=1),
                                   ids=np.concatenate([self.ids, np.arange(start, start + n, dtype=np.int64)]),
                                   origin=self.origin + ["added"] * n)

    def subset(self, keep: np.ndarray) -> KeyPointSet:
        """The key points where keep (M,) is True."""
        keep = np.asarray(keep, bool)
        return dataclasses.replace(self, ref=self.ref[keep], frames=self.frames[:, keep], valid=self.valid[:, keep],
                                   ids=self.ids[keep], origin=[o for o, k in zip(self.origin, keep) if k])

    def fill_sparse_frames(self, least: int) -> tuple[KeyPointSet, np.ndarray]:
        """Every frame with fewer than ``least`` usable key points given all of them, each missing one linearly
        interpolated in time between the frames where it is known (held at the ends of its track). Returns (the new
        set, (T,) bool the frames filled). A frame whose views show no face has no landmarks at all, and one with
        a handful cannot hold the deformation; its scan is still tracked, from key points its neighbours say.
        """
        sparse = self.valid.sum(1) < min(least, self.count)
        if not sparse.any():
            return self, sparse
        frames, valid = self.frames.copy(), self.valid.copy()
        t = np.arange(len(frames), dtype=np.float64)
        for m in range(self.count):
            known = self.valid[:, m]
            fill = sparse & ~known
            if fill.any() and known.any():
                for c in range(3):
                    frames[fill, m, c] = np.interp(t[fill], t[known], self.frames[known, m, c])
                valid[fill, m] = True
        return dataclasses.replace(self, frames=frames, valid=valid, origin=list(self.origin)), sparse

    def in_head(self, R: np.ndarray | None, t: np.ndarray | None) -> KeyPointSet:
        """The trajectories in the head's frame, R_t^T (K^t - t_t) for R (T, 3, 3), t (T, 3); R None: unchanged."""
        if R is None:
            return self
        local = np.einsum("tji,tmj->tmi", R, self.frames - t[:, None])
        return dataclasses.replace(self, frames=local, origin=list(self.origin))
