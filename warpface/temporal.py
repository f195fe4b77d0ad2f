"""The temporal low-pass over key-point trajectories, and the choice of its width by cross-validation.

Per-frame detector or registration noise averages out; smooth facial motion passes. Widths are in frames (median
frame steps). Shapes: T frames, M key points.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .keypoints import KeyPointSet

__all__ = ["SIGMA_GRID", "lowpass", "lowpass_in_head", "choose_sigma", "choose_sigmas"]

# the low-pass widths (frames) that automatic smoothing chooses from
SIGMA_GRID = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)


def _local_basis(times: np.ndarray, sigma_frames: float, degree: int):
    """Weights W (T, T) and polynomial bases X (T, T, degree + 1) of a local fit at each frame (rows) over all
    frames (columns); offsets in units of sigma, so the fits stay well conditioned.
    """
    step = float(np.median(np.diff(times)))
    u = (times[None, :] - times[:, None]) / (sigma_frames * step)
    return np.exp(-0.5 * u * u), np.stack([u ** k for k in range(degree + 1)], axis=-1)


def _ridge(degree: int) -> np.ndarray:
    """(degree + 1, degree + 1) relative ridge on the slope and curvature of a local fit: with few samples in the
    window the fit falls back to the weighted average instead of extrapolating.
    """
    return np.diag([0.0] + [1e-6] * degree)


def lowpass(kp: KeyPointSet, sigma_frames, times: np.ndarray, reference: int, columns: np.ndarray | None = None,
            degree: int = 0) -> KeyPointSet:
    """Key-point trajectories low-passed over time: at every frame, a Gaussian-weighted local polynomial fit of
    ``degree`` 0 (a moving average) or 2 (local quadratic, which keeps fast motion's peaks).

    sigma_frames: one width for every smoothed key point, or (M,) widths (0: unsmoothed; :func:`choose_sigmas`).
    times (T,); columns (M,) bool: the key points to smooth (default all). Missing samples get zero weight.
    Landmarks take their smoothed reference-frame position as K^0; added key points keep their exact reference
    position (a reference scan point).
    """
    sig = np.broadcast_to(np.asarray(sigma_frames, np.float64), (kp.count,))
    sel = np.ones(kp.count, bool) if columns is None else np.asarray(columns, bool).copy()
    sel &= sig > 0
    if not sel.any() or len(times) < 3:
        return kp
    f = kp.frames.copy()
    for value in np.unique(sig[sel]):
        _lowpass_columns(kp, f, np.flatnonzero(sel & (sig == value)), float(value), times, degree)
    ref = kp.ref.copy()
    lm = kp.is_landmark()
    ref[lm] = np.where(np.isfinite(f[reference, lm]), f[reference, lm], ref[lm])
    f[reference, ~lm] = ref[~lm]
    f[reference, lm] = ref[lm]
    return dataclasses.replace(kp, ref=ref, frames=f, valid=kp.valid.copy(), ids=kp.ids.copy(), origin=list(kp.origin))


def _lowpass_columns(kp: KeyPointSet, f: np.ndarray, cols: np.ndarray, sigma_frames: float, times: np.ndarray,
                     degree: int):
    """Smooth columns ``cols`` of frames f (T, M, 3) in place with one width."""
    x = np.where(kp.valid[:, cols, None], f[:, cols], 0.0)
    v = kp.valid[:, cols].astype(np.float64)
    W, X = _local_basis(times, sigma_frames, degree)
    sm = np.full(x.shape, np.nan)
    ridge = _ridge(degree)
    for t in range(len(times)):
        wv = W[t][:, None] * v                                            # (T, K)
        A = np.einsum("sk,sa,sb->kab", wv, X[t], X[t]) + ridge * wv.sum(0)[:, None, None]
        b = np.einsum("sk,sa,skd->kad", wv, X[t], x)
        ok = wv.sum(0) > 1e-9
        sm[t, ok] = np.linalg.solve(A[ok], b[ok])[:, 0]
    f[:, cols] = np.where(kp.valid[:, cols, None] & np.isfinite(sm), sm, f[:, cols])


def lowpass_in_head(kp: KeyPointSet, R: np.ndarray | None, t: np.ndarray | None, sigma_frames, times: np.ndarray,
                    reference: int, columns: np.ndarray | None = None, degree: int = 0) -> KeyPointSet:
    """:func:`lowpass` in the head's frame: the rigid head motion x = R_t y + t_t (R (T, 3, 3), t (T, 3)) is
    taken out before the low-pass and put back after, so a turning head does not lag behind. R None: world.
    """
    if R is None or not np.any(np.asarray(sigma_frames) > 0):
        return lowpass(kp, sigma_frames, times, reference, columns, degree)
    sm = lowpass(kp.in_head(R, t), sigma_frames, times, reference, columns, degree)
    back = np.einsum("tij,tmj->tmi", R, sm.frames) + t[:, None]
    return dataclasses.replace(sm, frames=np.where(np.isfinite(back), back, kp.frames))


def choose_sigma(kp: KeyPointSet, times: np.ndarray, degree: int = 0, grid=SIGMA_GRID,
                 columns: np.ndarray | None = None) -> float | None:
    """The low-pass width (frames) that minimises generalised cross-validation over the complete trajectories
    (Craven & Wahba): GCV = T sum ||(I - S) x||^2 / (T - tr S)^2 for the smoother matrix S. It picks a narrow
    filter for fast motion and a wide one for slow motion or noisy key points. None: too few frames or no
    trajectory seen in every frame. columns: (M,) bool, the key points to judge (default all).
    """
    scores, _ = _gcv(kp, times, degree, grid, columns)
    if scores is None:
        return None
    return float(grid[int(np.argmin(scores.sum(1)))])


def choose_sigmas(kp: KeyPointSet, times: np.ndarray, degree: int = 0, grid=SIGMA_GRID,
                  columns: np.ndarray | None = None, neighbours: int = 4) -> np.ndarray | None:
    """(M,) low-pass widths (frames), one per key point: the GCV of :func:`choose_sigma` summed over each key
    point and its ``neighbours - 1`` nearest at the reference frame (among the judged, complete ones), so a
    still nose bridge gets a wide filter while the lips beside a fast-opening mouth keep a narrow one. Key
    points not judged get 0 (left alone by :func:`lowpass`); judged ones with gaps take the pooled width of the
    complete ones. None: as :func:`choose_sigma`.
    """
    scores, full = _gcv(kp, times, degree, grid, columns)
    if scores is None:
        return None
    judged = np.ones(kp.count, bool) if columns is None else np.asarray(columns, bool)
    grid = np.asarray(grid, np.float64)
    out = np.zeros(kp.count)
    out[judged] = grid[int(np.argmin(scores.sum(1)))]
    idx = np.flatnonzero(full)
    k = min(max(int(neighbours), 1), len(idx))
    d = ((kp.ref[idx][:, None] - kp.ref[idx][None]) ** 2).sum(-1)
    near = np.argsort(d, axis=1)[:, :k]                                    # itself first
    out[idx] = grid[np.argmin(scores[:, near].sum(-1), axis=0)]
    return out


def _gcv(kp: KeyPointSet, times: np.ndarray, degree: int, grid, columns: np.ndarray | None):
    """GCV scores (len(grid), F) of the F complete judged trajectories, and their (M,) mask; (None, mask) where
    there are too few frames or none complete.
    """
    full = kp.valid.all(0) if columns is None else kp.valid.all(0) & np.asarray(columns, bool)
    T = len(times)
    if T < 5 or not full.any():
        return None, full
    x = kp.frames[:, full]                                                 # (T, F, 3)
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
