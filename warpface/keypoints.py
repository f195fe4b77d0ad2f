"""The key-point set of a tracking run: reference positions, per-frame positions and provenance."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["KeyPointSet"]

# the low-pass widths (frames) that automatic smoothing chooses from
SIGMA_GRID = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)


def _local_basis(times: np.ndarray, sigma_frames: float, degree: int):
    """Weights W (T, T) and polynomial bases X (T, T, degree + 1) of a local fit at each frame (rows) over all
    frames (columns); offsets in units of sigma, so the fits stay well conditioned."""
    step = float(np.median(np.diff(times)))
    u = (times[None, :] - times[:, None]) / (sigma_frames * step)
    return np.exp(-0.5 * u * u), np.stack([u ** k for k in range(degree + 1)], axis=-1)


def _ridge(degree: int) -> np.ndarray:
    """(degree + 1, degree + 1) relative ridge on the slope and curvature of a local fit: with few samples in the
    window the fit falls back to the weighted average instead of extrapolating."""
    return np.diag([0.0] + [1e-6] * degree)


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

    def _ibug_landmarks(self) -> np.ndarray | None:
        """(M,) bool of the landmarks when they are numbered as iBUG's 68 points (every id within 0-67), else None."""
        lm = self.is_landmark()
        ids = self.ids[lm]
        return lm if len(ids) and not ((ids < 0) | (ids > 67)).any() else None

    def has_contour(self, least: int = 9) -> bool:
        """Whether at least ``least`` of the iBUG jaw-contour landmarks (ids 0-16) are here, in a set numbered
        as iBUG's. Detected landmarks leave the contour out by default."""
        lm = self._ibug_landmarks()
        return lm is not None and int((lm & (self.ids <= 16)).sum()) >= least

    def width_scale(self, contour: float, brow: float) -> np.ndarray | None:
        """(M,) kernel-width multipliers: ``contour`` at the jaw-contour landmarks (iBUG ids 0-16), ``brow`` at the
        brows (17-26), 1 elsewhere and at added key points. None when both are 1, or when some landmark id lies
        outside 0-67 (not the iBUG 68-point numbering)."""
        lm = self._ibug_landmarks()
        if (contour == 1.0 and brow == 1.0) or lm is None:
            return None
        ids = self.ids
        out = np.ones(self.count)
        out[lm & (ids <= 16)] = contour
        out[lm & (ids >= 17) & (ids <= 26)] = brow
        return out

    def extend(self, ref: np.ndarray, frames: np.ndarray, valid: np.ndarray) -> "KeyPointSet":
        """A new set with key points appended (origin 'added', fresh ids above the current maximum)."""
        n = len(ref)
        start = int(self.ids.max()) + 1 if self.count else 0
        return KeyPointSet(np.concatenate([self.ref, ref]), np.concatenate([self.frames, frames], axis=1),
                           np.concatenate([self.valid, valid], axis=1),
                           np.concatenate([self.ids, np.arange(start, start + n, dtype=np.int64)]),
                           self.origin + ["added"] * n)

    def smoothed(self, sigma_frames, times: np.ndarray, reference: int, columns: np.ndarray | None = None,
                 degree: int = 0) -> "KeyPointSet":
        """Key-point trajectories low-passed over time: at every frame, a Gaussian-weighted (``sigma_frames``, in
        median frame steps) local polynomial fit of ``degree`` 0 (a moving average) or 2 (local quadratic).

        sigma_frames: one width for every smoothed key point, or (M,) widths, one per key point (0: unsmoothed;
        :meth:`choose_sigmas`). Missing samples get zero weight. Per-frame detector or registration noise averages
        out; smooth facial motion passes, and a local quadratic keeps fast motion's peaks, which a moving average
        flattens. Landmarks take their smoothed reference-frame position as K^0; added key points keep their exact
        reference position (a reference scan point)."""
        sig = np.broadcast_to(np.asarray(sigma_frames, np.float64), (self.count,))
        sel = np.ones(self.count, bool) if columns is None else np.asarray(columns, bool).copy()
        sel &= sig > 0
        if not sel.any() or len(times) < 3:
            return self
        f = self.frames.copy()
        for value in np.unique(sig[sel]):
            self._lowpass(f, np.flatnonzero(sel & (sig == value)), float(value), times, degree)
        ref = self.ref.copy()
        lm = self.is_landmark()
        ref[lm] = np.where(np.isfinite(f[reference, lm]), f[reference, lm], ref[lm])
        f[reference, ~lm] = ref[~lm]
        f[reference, lm] = ref[lm]
        return KeyPointSet(ref, f, self.valid.copy(), self.ids.copy(), list(self.origin))

    def _lowpass(self, f: np.ndarray, cols: np.ndarray, sigma_frames: float, times: np.ndarray, degree: int):
        """Smooth columns ``cols`` of frames f (T, M, 3) in place with one width."""
        x = np.where(self.valid[:, cols, None], f[:, cols], 0.0)
        v = self.valid[:, cols].astype(np.float64)
        W, X = _local_basis(times, sigma_frames, degree)
        sm = np.full(x.shape, np.nan)
        ridge = _ridge(degree)
        for t in range(len(times)):
            wv = W[t][:, None] * v                                            # (T, K)
            A = np.einsum("sk,sa,sb->kab", wv, X[t], X[t]) + ridge * wv.sum(0)[:, None, None]
            b = np.einsum("sk,sa,skd->kad", wv, X[t], x)
            ok = wv.sum(0) > 1e-9
            sm[t, ok] = np.linalg.solve(A[ok], b[ok])[:, 0]
        f[:, cols] = np.where(self.valid[:, cols, None] & np.isfinite(sm), sm, f[:, cols])

    def smoothed_in_head(self, R: np.ndarray | None, t: np.ndarray | None, sigma_frames, times: np.ndarray,
                         reference: int, columns: np.ndarray | None = None, degree: int = 0) -> "KeyPointSet":
        """:meth:`smoothed`, in the head's frame: the rigid head motion x = R_t y + t_t (R (T, 3, 3), t (T, 3)) is
        taken out before the low-pass and put back after, so a turning head does not lag behind. R None: world."""
        if R is None or not np.any(np.asarray(sigma_frames) > 0):
            return self.smoothed(sigma_frames, times, reference, columns, degree)
        sm = self.in_head(R, t).smoothed(sigma_frames, times, reference, columns, degree)
        back = np.einsum("tij,tmj->tmi", R, sm.frames) + t[:, None]
        return KeyPointSet(sm.ref, np.where(np.isfinite(back), back, self.frames), sm.valid, sm.ids, sm.origin)

    def in_head(self, R: np.ndarray | None, t: np.ndarray | None) -> "KeyPointSet":
        """The trajectories in the head's frame, R_t^T (K^t - t_t); R None: unchanged."""
        if R is None:
            return self
        local = np.einsum("tji,tmj->tmi", R, self.frames - t[:, None])
        return KeyPointSet(self.ref, local, self.valid, self.ids, list(self.origin))

    def choose_sigma(self, times: np.ndarray, degree: int = 0, grid=SIGMA_GRID,
                     columns: np.ndarray | None = None) -> float | None:
        """The low-pass width (frames) that minimises generalised cross-validation over the complete trajectories
        (Craven & Wahba): GCV = T sum ||(I - S) x||^2 / (T - tr S)^2 for the smoother matrix S. It picks a narrow
        filter for fast motion and a wide one for slow motion or noisy key points. None: too few frames or no
        trajectory seen in every frame. columns: (M,) bool, the key points to judge (default all)."""
        scores, full = self._gcv(times, degree, grid, columns)
        if scores is None:
            return None
        return float(grid[int(np.argmin(scores.sum(1)))])

    def choose_sigmas(self, times: np.ndarray, degree: int = 0, grid=SIGMA_GRID, columns: np.ndarray | None = None,
                      neighbours: int = 4) -> np.ndarray | None:
        """(M,) low-pass widths (frames), one per key point: the GCV of :meth:`choose_sigma` summed over each key
        point and its ``neighbours - 1`` nearest at the reference frame (among the judged, complete ones), so a
        still nose bridge gets a wide filter while the lips beside a fast-opening mouth keep a narrow one. Key
        points not judged get 0 (left alone by :meth:`smoothed`); judged ones with gaps take the pooled width of
        the complete ones. None: as :meth:`choose_sigma`."""
        scores, full = self._gcv(times, degree, grid, columns)
        if scores is None:
            return None
        judged = np.ones(self.count, bool) if columns is None else np.asarray(columns, bool)
        grid = np.asarray(grid, np.float64)
        out = np.zeros(self.count)
        out[judged] = grid[int(np.argmin(scores.sum(1)))]
        idx = np.flatnonzero(full)
        k = min(max(int(neighbours), 1), len(idx))
        d = ((self.ref[idx][:, None] - self.ref[idx][None]) ** 2).sum(-1)
        near = np.argsort(d, axis=1)[:, :k]                                    # itself first
        out[idx] = grid[np.argmin(scores[:, near].sum(-1), axis=0)]
        return out

    def _gcv(self, times: np.ndarray, degree: int, grid, columns: np.ndarray | None):
        """GCV scores (len(grid), F) of the F complete judged trajectories, and their (M,) mask; (None, mask) where
        there are too few frames or none complete."""
        full = self.valid.all(0) if columns is None else self.valid.all(0) & np.asarray(columns, bool)
        T = len(times)
        if T < 5 or not full.any():
            return None, full
        x = self.frames[:, full]                                               # (T, F, 3)
        scores = np.full((len(grid), x.shape[1]), np.inf)
        for i, sig in enumerate(grid):
            W, X = _local_basis(times, sig, degree)
            S = np.empty((T, T))
            for t in range(T):
                A = (X[t] * W[t][:, None]).T @ X[t] + _ridge(degree) * W[t].sum()
                S[t] = np.linalg.solve(A, (X[t] * W[t][:, None]).T)[0]
            dof = T - np.trace(S)
            if dof < 1e-6:
                continue
            r = x - np.einsum("ts,skd->tkd", S, x)
            scores[i] = T * (r * r).sum((0, 2)) / dof ** 2
        return scores, full

    def subset(self, keep: np.ndarray) -> "KeyPointSet":
        keep = np.asarray(keep, bool)
        return KeyPointSet(self.ref[keep], self.frames[:, keep], self.valid[:, keep], self.ids[keep],
                           [o for o, k in zip(self.origin, keep) if k])
