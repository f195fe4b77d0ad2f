"""The key-point set of a tracking run: reference positions, per-frame positions and provenance."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["KeyPointSet"]


@dataclass
class KeyPointSet:
    """M key points over T frames.

    ref: (M, 3) positions in the reference frame (K^0). frames: (T, M, 3) positions K^t (NaN where missing).
    valid: (T, M) bool, used in that frame's fit. ids: (M,) int64. origin: M strings 'landmark' or 'added'.
    """

    ref: np.ndarray
    frames: np.ndarray
    valid: np.ndarray
    ids: np.ndarray
    origin: list

    @classmethod
    def from_landmarks(cls, keypoints: np.ndarray, ids: np.ndarray, reference: int) -> "KeyPointSet":
        """keypoints (T, K, 3) with NaN for missing; key points missing at the reference frame are dropped."""
        ok_ref = np.isfinite(keypoints[reference]).all(1)
        kp = keypoints[:, ok_ref].astype(np.float64)
        valid = np.isfinite(kp).all(-1)
        return cls(kp[reference].copy(), kp, valid, np.asarray(ids)[ok_ref].astype(np.int64), ["landmark"] * int(ok_ref.sum()))

    @property
    def count(self) -> int:
        return len(self.ref)

    def is_landmark(self) -> np.ndarray:
        return np.array([o == "landmark" for o in self.origin], bool)

    def extend(self, ref: np.ndarray, frames: np.ndarray, valid: np.ndarray) -> "KeyPointSet":
        """A new set with key points appended (origin 'added', fresh ids above the current maximum)."""
        n = len(ref)
        start = int(self.ids.max()) + 1 if self.count else 0
        return KeyPointSet(np.concatenate([self.ref, ref]), np.concatenate([self.frames, frames], axis=1),
                           np.concatenate([self.valid, valid], axis=1),
                           np.concatenate([self.ids, np.arange(start, start + n, dtype=np.int64)]),
                           self.origin + ["added"] * n)

    def smoothed(self, sigma_frames: float, times: np.ndarray, reference: int, columns: np.ndarray | None = None) -> "KeyPointSet":
        """Key-point trajectories low-passed over time with a Gaussian of ``sigma_frames`` (in median frame steps).

        Missing samples get zero weight. Per-frame detector or registration noise averages out; smooth facial
        motion passes. Landmarks take their smoothed reference-frame position as K^0; added key points keep their
        exact reference position (a reference scan point)."""
        if sigma_frames <= 0 or len(times) < 3:
            return self
        step = float(np.median(np.diff(times)))
        u = (times[:, None] - times[None, :]) / (sigma_frames * step)
        w = np.exp(-0.5 * u * u)                                   # (T, T)
        cols = np.arange(self.count) if columns is None else np.flatnonzero(columns)
        f = self.frames.copy()
        x = np.where(self.valid[:, cols, None], f[:, cols], 0.0)
        v = self.valid[:, cols].astype(np.float64)
        num = np.einsum("ts,skd->tkd", w, x)
        den = np.einsum("ts,sk->tk", w, v)[..., None]
        sm = np.where(den > 1e-9, num / np.maximum(den, 1e-9), np.nan)
        f[:, cols] = np.where(self.valid[:, cols, None], sm, f[:, cols])
        ref = self.ref.copy()
        lm = self.is_landmark()
        ref[lm] = np.where(np.isfinite(f[reference, lm]), f[reference, lm], ref[lm])
        f[reference, ~lm] = ref[~lm]
        f[reference, lm] = ref[lm]
        return KeyPointSet(ref, f, self.valid.copy(), self.ids.copy(), list(self.origin))

    def smoothed_in_head(self, R: np.ndarray | None, t: np.ndarray | None, sigma_frames: float, times: np.ndarray,
                         reference: int, columns: np.ndarray | None = None) -> "KeyPointSet":
        """:meth:`smoothed`, in the head's frame: the rigid head motion x = R_t y + t_t (R (T, 3, 3), t (T, 3)) is
        taken out before the low-pass and put back after, so a turning head does not lag behind. R None: world."""
        if R is None or sigma_frames <= 0:
            return self.smoothed(sigma_frames, times, reference, columns)
        local = np.einsum("tji,tmj->tmi", R, self.frames - t[:, None])            # R^T (K - t)
        sm = KeyPointSet(self.ref, local, self.valid, self.ids, list(self.origin)).smoothed(
            sigma_frames, times, reference, columns)
        back = np.einsum("tij,tmj->tmi", R, sm.frames) + t[:, None]
        return KeyPointSet(sm.ref, np.where(np.isfinite(back), back, self.frames), sm.valid, sm.ids, sm.origin)

    def subset(self, keep: np.ndarray) -> "KeyPointSet":
        keep = np.asarray(keep, bool)
        return KeyPointSet(self.ref[keep], self.frames[:, keep], self.valid[:, keep], self.ids[keep],
                           [o for o, k in zip(self.origin, keep) if k])
