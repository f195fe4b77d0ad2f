"""Frames a capture has but cannot track (an empty scan): the output still gets a sample at each of them, so the
cache has one at every capture time code. The sample is the reference points moved by a thin-plate RBF with an
affine term of that frame's key points (the landmark-only deformation of paper section 4), or, with too few key
points there, interpolated in time between the tracked frames beside it. Its trackingError is NaN and
``warpface:tracked`` is False there.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .capture import Capture
from .rbf import evaluate_numpy, fit_rbf
from .settings import RBFSettings
from .tracking import MIN_FRAME_KEYPOINTS, TrackResult

__all__ = ["fill_skipped_frames"]


def fill_skipped_frames(result: TrackResult, capture: Capture) -> TrackResult:
    """``result`` with a sample at each of ``capture.skipped_times`` inserted in time order; unchanged when the
    capture skipped none.
    """
    skipped = np.asarray(capture.skipped_times, np.float64)
    if len(skipped) == 0:
        return result
    times = np.concatenate([result.times, skipped])
    order = np.argsort(times, kind="stable")
    T0, n = len(result.times), result.points.shape[1]
    points = np.empty((len(times), n, 3), np.float32)
    error = np.full((len(times), n), np.nan, np.float32)
    kp = result.keypoints
    kpos = np.empty((len(times), kp.count, 3), np.float32)
    valid = np.zeros((len(times), kp.count), bool)
    conf = np.zeros((len(times), kp.count), np.float32)
    points[:T0], error[:T0], kpos[:T0], valid[:T0], conf[:T0] = (result.points, result.error, kp.positions, kp.valid,
                                                                  kp.confidence)
    for s, t in enumerate(skipped):
        points[T0 + s], kpos[T0 + s] = _sample(result, capture, t, s)
    tracked = np.concatenate([np.ones(T0, bool) if result.tracked is None else result.tracked,
                              np.zeros(len(skipped), bool)])
    keypoints = dataclasses.replace(kp, positions=kpos[order], valid=valid[order], confidence=conf[order])
    return dataclasses.replace(result, times=times[order], points=points[order], error=error[order],
                               keypoints=keypoints, tracked=tracked[order],
                               head=None if result.head is None else _head_at(result, times, order))


def _sample(result: TrackResult, capture: Capture, t: float, s: int):
    """(points (N, 3), key points (M, 3)) at skipped time t: deformed by its own key points, else interpolated."""
    ref = int(np.argmin(np.abs(result.times - capture.times[capture.reference])))
    kp = result.keypoints
    mine = None
    if capture.skipped_keypoints is not None:
        col = {int(i): c for c, i in enumerate(capture.keypoint_ids)}
        mine = np.full((kp.count, 3), np.nan)
        for m, (i, o) in enumerate(zip(kp.ids, kp.origin)):
            if o == "landmark" and int(i) in col:
                mine[m] = capture.skipped_keypoints[s, col[int(i)]]
    ok = np.zeros(kp.count, bool) if mine is None else np.isfinite(mine).all(1) & np.isfinite(kp.positions[ref]).all(1)
    if ok.sum() >= MIN_FRAME_KEYPOINTS:
        model = fit_rbf(kp.positions[ref][ok].astype(np.float64), mine[ok][None], np.ones((1, int(ok.sum())), bool),
                        RBFSettings(kernel="thin_plate", affine=True, smoothing=0.0, select="fixed"),
                        mm_per_unit=capture.mm_per_unit)
        P = evaluate_numpy(model, result.points[ref], 0)
        K = evaluate_numpy(model, kp.positions[ref], 0)
        return P.astype(np.float32), np.where(ok[:, None], mine, K).astype(np.float32)
    return _interpolated(result.times, result.points, t), _interpolated(result.times, kp.positions, t)


def _interpolated(times: np.ndarray, values: np.ndarray, t: float) -> np.ndarray:
    """Values (T, ...) linearly interpolated at time t between the samples beside it (the nearest beyond the ends)."""
    j = int(np.searchsorted(times, t))
    if j == 0 or j == len(times):
        return values[min(j, len(times) - 1)].astype(np.float32)
    a = (t - times[j - 1]) / (times[j] - times[j - 1])
    return ((1 - a) * values[j - 1] + a * values[j]).astype(np.float32)


def _head_at(result: TrackResult, times: np.ndarray, order: np.ndarray):
    """The head motion with the skipped frames' interpolated (rotations by the nearer tracked frame's)."""
    from .tracking import HeadMotion
    T0 = len(result.times)
    R = np.concatenate([result.head.rotation, np.zeros((len(times) - T0, 3, 3))])
    t = np.concatenate([result.head.translation, np.zeros((len(times) - T0, 3))])
    for k in range(T0, len(times)):
        j = int(np.argmin(np.abs(result.times - times[k])))
        R[k] = result.head.rotation[j]
        t[k] = _interpolated(result.times, result.head.translation, times[k])
    return HeadMotion(R[order], t[order])
