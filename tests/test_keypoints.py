import numpy as np
import pytest

from warpface.keypoints import KeyPointSet
from warpface.settings import TemporalSettings
from warpface.temporal import choose_sigma, choose_sigmas, lowpass


def _set(frames: np.ndarray, valid: np.ndarray | None = None) -> KeyPointSet:
    T, M, _ = frames.shape
    return KeyPointSet(frames[0].copy(), frames.copy(), np.ones((T, M), bool) if valid is None else valid,
                       np.arange(M), ["landmark"] * M)


def _bump(T: int, width: float) -> np.ndarray:
    """(T,) a mouth opening and closing over ``width`` frames, 10 units at the peak."""
    t = np.arange(T, dtype=float)
    return 10.0 * np.exp(-0.5 * ((t - T / 2) / width) ** 2)


def test_local_quadratic_keeps_a_fast_peak_that_a_moving_average_flattens():
    T, M = 14, 30
    truth = np.zeros((T, M, 3))
    truth[..., 1] = _bump(T, 2.0)[:, None]
    noisy = truth + np.random.default_rng(0).normal(0, 0.8, truth.shape)
    times = np.arange(T, dtype=float)
    kp = _set(noisy)
    peak = T // 2
    avg = lowpass(kp, 1.5, times, 0, degree=0)
    quad = lowpass(kp, 1.5, times, 0, degree=2)
    loss = lambda k: truth[peak, :, 1].mean() - k.frames[peak, :, 1].mean()     # noqa: E731
    assert loss(avg) > 1.5 and abs(loss(quad)) < 0.4 * loss(avg)                 # the average flattens the peak
    err = lambda k: np.linalg.norm(k.frames - truth, axis=-1).mean()            # noqa: E731
    assert err(quad) < 0.75 * err(kp)                                            # both remove noise
    assert err(quad) < 0.9 * err(avg)


def test_missing_samples_get_no_weight_and_stay_missing():
    T, M = 10, 4
    truth = np.zeros((T, M, 3))
    truth[..., 0] = np.linspace(0, 9, T)[:, None]                                # a steady drift
    valid = np.ones((T, M), bool)
    valid[3:5, 1] = False
    frames = truth.copy()
    frames[~valid] = np.nan
    sm = lowpass(_set(frames, valid), 2.0, np.arange(T, dtype=float), 0, degree=2)
    np.testing.assert_allclose(sm.frames[valid], truth[valid], atol=1e-4)       # a line passes a local quadratic
    assert np.isnan(sm.frames[~valid]).all()


def test_cross_validation_picks_narrow_filters_for_fast_motion_and_wide_ones_for_slow():
    rng = np.random.default_rng(1)
    picks = {}
    for name, T, width in (("fast", 10, 1.0), ("slow", 40, 8.0)):
        truth = np.zeros((T, 40, 3))
        truth[..., 1] = _bump(T, width)[:, None] * rng.uniform(0.5, 1.5, 40)
        kp = _set(truth + rng.normal(0, 0.5, truth.shape))
        picks[name] = choose_sigma(kp, np.arange(T, dtype=float), degree=0)
    assert picks["fast"] <= 1.0 and picks["slow"] >= 2.0
    short = _set(np.zeros((3, 5, 3)))
    assert choose_sigma(short, np.arange(3, dtype=float)) is None                # too few frames to say


def test_per_key_point_widths_follow_the_local_motion():
    """A still cluster (a nose bridge) beside a fast one (lips): pooled over neighbours, each gets its own width."""
    rng = np.random.default_rng(2)
    T, M = 24, 40
    truth = np.zeros((T, M, 3))
    truth[:, M // 2:, 1] = _bump(T, 1.2)[:, None]                                # the second half opens fast
    kp = _set(truth + rng.normal(0, 0.6, truth.shape))
    kp.ref[M // 2:, 0] += 100.0                                                  # two clusters, far apart
    times = np.arange(T, dtype=float)
    sig = choose_sigmas(kp, times, neighbours=4)
    one = choose_sigma(kp, times)
    assert sig.shape == (M,)
    assert np.median(sig[: M // 2]) >= 3.0 and np.median(sig[M // 2:]) <= 1.0
    err = lambda k, cols: np.linalg.norm(k.frames[:, cols] - truth[:, cols], axis=-1).mean()   # noqa: E731
    per, glob = lowpass(kp, sig, times, 0), lowpass(kp, one, times, 0)
    still = np.arange(M // 2)
    assert err(per, still) < 0.8 * err(glob, still)                              # the still half: wider, quieter
    assert err(per, np.arange(M)) < err(glob, np.arange(M))
    # per-column widths are the same as smoothing each column with its own scalar
    col = lowpass(kp, sig[0], times, 0, columns=np.arange(M) == 0)
    np.testing.assert_allclose(per.frames[:, 0], col.frames[:, 0])
    # a track with a gap cannot be cross-validated on its own: it takes the width of the complete ones
    gap = kp.valid.copy()
    gap[5, 0] = False
    holed = KeyPointSet(kp.ref, np.where(gap[..., None], kp.frames, np.nan), gap, kp.ids, kp.origin)
    assert choose_sigmas(holed, times, neighbours=4)[0] == choose_sigma(holed, times)
    # key points that are not judged get 0 and stay as they are
    part = choose_sigmas(kp, times, columns=np.arange(M) < 5)
    assert (part[5:] == 0).all() and (part[:5] > 0).all()
    np.testing.assert_array_equal(lowpass(kp, part, times, 0).frames[:, 5:], kp.frames[:, 5:])


@pytest.mark.parametrize("bad", [-1.0, "fast", True])
def test_smoothing_settings_are_validated(bad):
    with pytest.raises(ValueError):
        TemporalSettings(sigma_frames=bad)
    with pytest.raises(ValueError):
        TemporalSettings(filter="median")
    with pytest.raises(ValueError):
        TemporalSettings(neighbours=-1)


def test_contour_and_brow_widths_follow_the_ibug_ids_and_spare_added_key_points():
    rng = np.random.default_rng(0)
    ids = np.arange(68)
    kp = KeyPointSet.from_landmarks(rng.normal(size=(3, 68, 3)), ids, 0)
    kp = kp.extend(rng.normal(size=(2, 3)), rng.normal(size=(3, 2, 3)), np.ones((3, 2), bool))
    w = kp.width_scale(1.5, 0.5)
    assert w.shape == (70,)
    assert (w[:17] == 1.5).all() and (w[17:27] == 0.5).all() and (w[27:] == 1.0).all()   # added ones too
    assert kp.width_scale(1.0, 1.0) is None
    other = KeyPointSet.from_landmarks(rng.normal(size=(3, 5, 3)), np.array([0, 3, 100, 101, 102]), 0)
    assert other.width_scale(1.5, 0.5) is None              # not the iBUG numbering: one width for all


def test_the_contour_is_there_only_with_enough_ibug_jaw_landmarks():
    rng = np.random.default_rng(1)
    full = KeyPointSet.from_landmarks(rng.normal(size=(2, 68, 3)), np.arange(68), 0)
    inner = KeyPointSet.from_landmarks(rng.normal(size=(2, 51, 3)), np.arange(17, 68), 0)     # a detector's default
    other = KeyPointSet.from_landmarks(rng.normal(size=(2, 20, 3)), np.arange(100, 120), 0)
    assert full.has_contour() and not inner.has_contour() and not other.has_contour()


def test_markers_beside_ibug_landmarks_keep_the_ibug_rules_for_the_landmarks():
    # dots painted on the forehead and chin, numbered from 68 up beside iBUG's 68: the rules read the 68, the
    # markers are plain landmarks (one width); with another numbering the rules stay off
    from warpface.capture import Capture
    rng = np.random.default_rng(2)
    ids = np.r_[np.arange(68), 100, 101, 102]
    kp = KeyPointSet.from_landmarks(rng.normal(size=(2, 71, 3)), ids, 0)
    w = kp.width_scale(1.5, 0.5)
    assert (w[:17] == 1.5).all() and (w[17:27] == 0.5).all() and (w[27:] == 1.0).all() and kp.has_contour()

    def capture(keypoint_ids):
        n = len(keypoint_ids)
        return Capture(path="c", scan_prim="s", keypoints_prim="k", times=np.arange(2.0),
                       scans=[np.zeros((4, 3), np.float32)] * 2, keypoints=np.zeros((2, n, 3), np.float32),
                       keypoint_ids=np.asarray(keypoint_ids, np.int64), reference=0, meters_per_unit=0.01)

    assert capture(ids).ibug_numbered and capture(np.r_[np.arange(17, 68), 500]).ibug_numbered
    assert not capture(np.arange(100, 167)).ibug_numbered
    assert not capture(np.r_[np.arange(20, 68), 500]).ibug_numbered       # not iBUG's inner 51 beside them


def test_sparse_frames_get_their_missing_key_points_from_the_frames_beside_them():
    T, M = 6, 10
    t = np.arange(T, dtype=float)
    frames = np.stack([np.c_[t * (m + 1), -t, np.full(T, float(m))] for m in range(M)], 1)   # (T, M, 3), linear
    valid = np.ones((T, M), bool)
    valid[2] = False                       # a frame where no face was found
    valid[4, :5] = False                   # one with 5 of 10: too few, filled
    valid[1, :1] = False                   # one with 9 of 10: enough, left as it is
    valid[5, 7] = False                    # the last frame lacks one (enough left): not filled
    kp = _set(np.where(valid[..., None], frames, np.nan), valid)
    out, filled = kp.fill_sparse_frames(8)
    assert filled.tolist() == [False, False, True, False, True, False]
    assert out.valid[2].all() and out.valid[4].all() and not out.valid[1, 0] and not out.valid[5, 7]
    np.testing.assert_allclose(out.frames[2], frames[2])          # linear motion: interpolation is exact
    np.testing.assert_allclose(out.frames[4, :5], frames[4, :5])
    assert np.isnan(out.frames[1, 0]).all() and np.isnan(kp.frames[2]).all()   # the set it came from is unchanged
    same, none = _set(frames).fill_sparse_frames(8)
    assert not none.any() and same.valid.all()
