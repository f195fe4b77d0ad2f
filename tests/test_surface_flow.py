"""The colour flow (warpface.surface_flow): tracked points slid along the scan until their colours match."""
import numpy as np

from warpface.nearest import FrameIndex
from warpface.progress import Reporter
from warpface.settings import ColourFlowSettings
from warpface.surface_flow import colour_flow

MM = 10.0        # stage units are cm


def _plane(rng, n, half=2.0):
    """N points (n, 3) sampled at random on the plane z = 0 within +-half cm."""
    return np.c_[rng.uniform(-half, half, (n, 2)), np.zeros(n)].astype(np.float32)


def _pattern(p):
    """A skin-like luminance pattern (n,) over points p (n, 3) cm: waves 2-5 mm long in three directions."""
    return (0.5 + 0.06 * np.cos(20.0 * p[:, 0] + 3.0 * p[:, 1]) + 0.05 * np.cos(14.0 * p[:, 1] - 6.0 * p[:, 0] + 0.5)
            + 0.04 * np.cos(25.0 * (p[:, 0] + p[:, 1]))).astype(np.float32)


def _snap(P, reference, measure=True):
    """The tracker's snap for a plane z = 0 (P: host (T, n, 3) or Warp (T, n) vec3): onto it; the distance to it;
    per-frame sums (T, 2).
    """
    out = np.array(P.numpy() if hasattr(P, "numpy") else P, np.float32)
    out[..., 2] = 0.0
    d = np.zeros(out.shape[:2], np.float32)
    return out, d, np.zeros((len(out), 2))


def _capture(rng, shift, colour):
    """A reference frame and a frame whose skin slid by ``shift`` (3,) cm along the plane, each sampled afresh
    (6,400 points, about 0.5 mm apart); colour(points, frame) gives each point's colour.
    """
    ref, moved = _plane(rng, 6400), _plane(rng, 6400)
    cols = [colour(ref, 0), colour(moved - shift, 1)]
    return ref, [ref, moved], cols


def test_the_flow_finds_a_slide_that_the_plane_cannot_show(device):
    rng = np.random.default_rng(3)
    shift = np.array([0.04, -0.03, 0.0], np.float32)           # 0.5 mm along the plane
    # the moved frame's skin is seen 10 % brighter, with 0.5 % sensor noise
    ref, scans, cols = _capture(rng, shift, lambda p, f: (1.0 + 0.1 * f) * _pattern(p)
                                + rng.normal(scale=0.005, size=len(p)).astype(np.float32))
    index = FrameIndex(scans, device=device, colours=cols)
    inner = np.flatnonzero(np.abs(ref[:, :2]).max(1) < 1.5)[:400]
    start = np.stack([ref[inner], ref[inner]])                 # the key points' guess: no slide
    # a read and a window to suit the pattern's 2-5 mm waves; a prior of 1 mm: the slide is past the default's
    # trust in the key points
    scale = dict(blur_mm=0.8, window_mm=4.0)
    weak = ColourFlowSettings(iterations=8, prior_mm=1.0, **scale)
    out, _, _ = colour_flow(start, ref[inner], index, 0, weak, MM, _snap, Reporter(True))
    found = out[1] - ref[inner]
    err = np.linalg.norm(found - shift, axis=1)
    assert np.median(err) < 0.5 * np.linalg.norm(shift), (np.median(err), found.mean(0))
    assert np.linalg.norm(found.mean(0) - shift) < 0.3 * np.linalg.norm(shift), found.mean(0)
    np.testing.assert_array_equal(out[0], ref[inner])          # the reference frame stays exact
    # the default prior trusts the key points more: the same pattern moves them less far
    held, _, _ = colour_flow(start, ref[inner], index, 0, ColourFlowSettings(iterations=8, **scale), MM, _snap,
                             Reporter(True))
    assert 0.2 * np.linalg.norm(shift) < np.linalg.norm((held[1] - ref[inner]).mean(0)) < np.linalg.norm(found.mean(0))
    # each step is at most step_mm long
    one, _, _ = colour_flow(start, ref[inner], index, 0, ColourFlowSettings(iterations=1, step_mm=0.1, **scale), MM,
                            _snap, Reporter(True))
    assert np.linalg.norm(one[1] - start[1], axis=1).max() <= 0.01 + 1e-6


def test_plain_skin_stays_where_the_key_points_put_it(device):
    # a colour without a pattern, only sensor noise: its gradients are noise, and pull nothing
    rng = np.random.default_rng(4)
    ref, scans, cols = _capture(rng, np.zeros(3, np.float32),
                                lambda p, f: np.full(len(p), 0.5, np.float32)
                                + rng.normal(scale=0.005, size=len(p)).astype(np.float32))
    index = FrameIndex(scans, device=device, colours=cols)
    inner = np.flatnonzero(np.abs(ref[:, :2]).max(1) < 1.5)[:400]
    start = np.stack([ref[inner], ref[inner]])
    out, _, _ = colour_flow(start, ref[inner], index, 0, ColourFlowSettings(), MM, _snap, Reporter(True))
    moved = np.linalg.norm(out[1] - start[1], axis=1) * MM
    assert moved.mean() < 0.03, moved.mean()                   # mm


def test_each_frames_noise_is_the_median_ratio_of_its_reads(device):
    # the per-frame noise ratio, sorted on the device, equals numpy's medians over the readable reads (odd and
    # even counts; unreadable reads, variance -1, left out in either frame)
    import warp as wp

    from warpface.surface_flow import _FrameNoise
    for F, V in ((3, 7), (2, 8), (4, 2000)):
        rng = np.random.default_rng(F)
        value = rng.random(F * V).astype(np.float32)
        var = (0.01 * rng.random((F * V, 2))).astype(np.float32)
        var[::5, 0] = -1.0
        ref_value = rng.random(V).astype(np.float32)
        ref_var = (0.01 * rng.random((V, 2))).astype(np.float32)
        ref_var[::3, 0] = -1.0
        var[(F - 1) * V:, 0] = -1.0                      # a frame with nothing readable: ratio 1
        noise = _FrameNoise(wp.array(ref_value, dtype=float, device=device),
                            wp.array(ref_var, dtype=wp.vec2, device=device))
        got = noise(wp.array(value, dtype=float, device=device), wp.array(var, dtype=wp.vec2, device=device), F)
        want = np.ones(F, np.float32)
        for f in range(F):
            ok = (var.reshape(F, V, 2)[f, :, 0] >= 0) & (ref_var[:, 0] >= 0)
            if ok.any():
                pred = float(np.median(var.reshape(F, V, 2)[f, ok, 0] + ref_var[ok, 0]))
                diff = float(np.median((value.reshape(F, V)[f, ok] - ref_value[ok]) ** 2))
                want[f] = max(1.0, diff / max(pred, 1e-20))
        assert (want[:-1] > 1.0).all() and want[-1] == 1.0
        np.testing.assert_array_equal(got, want)
