import numpy as np
import pytest

import warpface
from warpface.insertion import select_candidates
from warpface.nearest import PointIndex
from warpface.settings import (
    ColourFlowSettings,
    HeadMotionSettings,
    InsertionSettings,
    RBFSettings,
    RegistrationSettings,
    TemporalSettings,
    TrackSettings,
)


def _true_error(res, cap_dict, ref):
    # the sample generator keeps where each reference sample really went (outliers excluded)
    truth = cap_dict["truth"]
    n = truth.shape[1]
    return np.linalg.norm(res.points[1:, :n] - truth[1:], axis=2).mean()


def test_candidate_selection_finds_planted_error_peaks(device, monkeypatch):
    rng = np.random.default_rng(0)
    g = np.linspace(-10, 10, 120)
    X, Y = np.meshgrid(g, g)
    pts = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)].astype(np.float32)
    peaks = np.array([[-5.0, -5.0], [5.0, 4.0], [0.0, 6.0]])
    T = 6
    amp = np.linspace(0, 1, T)
    bump = sum(np.exp(-((pts[:, 0] - px) ** 2 + (pts[:, 1] - py) ** 2) / 2.0) for px, py in peaks)
    err = amp[:, None] * bump[None] + 0.02 * rng.random((T, len(pts)))
    idx = PointIndex(pts, device=device)
    s = InsertionSettings(candidates=3000, max_new=10)
    picked, info = select_candidates(idx, err.astype(np.float32), np.ones(len(pts), bool), 0, s, 2.5, rng)
    found = pts[picked][:, :2]
    for p in peaks:
        assert np.linalg.norm(found - p, axis=1).min() < 1.0, (p, found)
    assert len(picked) <= 10
    # a GPU walks each neighbourhood with several lanes; any lane count finds the same neighbours and picks
    import warpface.insertion as ins
    runs = {}
    for lanes in (1, 5):
        monkeypatch.setattr(ins, "_lanes", lambda dev, k=lanes: k)
        got, start, _ = ins.gather_within(idx, pts[:50], np.full(50, -1), 2.5, 40)
        again, info_l = select_candidates(idx, err.astype(np.float32), np.ones(len(pts), bool), 0, s, 2.5,
                                          np.random.default_rng(1))
        runs[lanes] = (got, start, again, info_l)
    for a, b in zip(runs[1], runs[5]):
        assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b
    # the gather is the ball itself when the cap allows it (and an even subsample in grid order when not)
    got, start, take = ins.gather_within(idx, pts[:50], np.full(50, -1), 2.5, 100_000)
    d = np.linalg.norm(pts[:50, None] - pts[None], axis=2)
    for p in range(50):
        ball = got[start[p]:start[p + 1]]
        assert len(np.unique(ball)) == len(ball)
        # float32 distances decide the rim: compare away from it
        assert set(np.flatnonzero(d[p] <= 2.5 - 1e-4)) <= set(ball) <= set(np.flatnonzero(d[p] <= 2.5 + 1e-4))
    got, start = runs[5][:2]
    for p in range(50):
        sub = got[start[p]:start[p + 1]]
        n = len(np.flatnonzero(d[p] <= 2.5 + 1e-4))
        assert len(np.unique(sub)) == len(sub) and 40 >= len(sub) >= n // -(-n // 40) - 1
        assert (d[p, sub] <= 2.5 + 1e-4).all()
    assert runs[1][3]["temporal"] < runs[1][3]["local_maxima"]     # the temporal filter ran and dropped some


@pytest.mark.parametrize("mode", ["error", "random"])
def test_insertion_lowers_the_error_and_stops(device, sample, mode):
    cap_dict = sample.build_capture(points=4000, frames=5, seed=5)
    import os
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "c.usdc")
        sample.write_capture(p, cap_dict)
        cap = warpface.read_capture(p)
    s0 = TrackSettings(device=device, insertion=InsertionSettings(iterations=0))
    s3 = TrackSettings(device=device, insertion=InsertionSettings(iterations=4, candidates=1500, selection=mode,
                                                                  tolerance=0.01))
    r0 = warpface.track(cap, s0)
    r3 = warpface.track(cap, s3)
    loop = [r for r in r3.iterations if r.stage is None]
    table = [r for r in loop if not r.rejected]
    assert table[-1].mean_mm < r0.iterations[0].mean_mm
    assert len(loop) <= 5
    assert r3.iterations[-1].stage == "surface projection"
    assert r3.iterations[-1].mean_mm <= table[-1].mean_mm
    # stopping rule: the loop ended because of the iteration cap, a rejected step, or < 1 % improvement
    last = loop[-1]
    if len(loop) < 5 and not last.rejected:
        prev = loop[-2]
        assert (prev.mean_mm - last.mean_mm) / prev.mean_mm < 0.01 or last.selected == 0
    assert (np.array(r3.keypoints.origin) == "added").sum() > 0
    # the low-pass widths chosen by cross-validation are in the table (the median of the per-key-point ones):
    # the landmarks' and each new batch's
    from warpface.temporal import SIGMA_GRID
    assert all(min(SIGMA_GRID) <= r.smoothing_frames <= max(SIGMA_GRID) for r in r0.iterations[:1] + loop)
    if mode == "error":
        # this sample's 30 landmarks are nearly exact (0.5 mm noise), so landmarks alone track it to about 0.9 mm
        # once their low-pass runs in the head's frame; insertion may not buy much here, but must stay accurate
        e3, e0 = _true_error(r3, cap_dict, 0), _true_error(r0, cap_dict, 0)
        assert e3 < 0.15 and e3 < 1.4 * e0, (e3, e0)


def test_deterministic_for_a_seed(device, small_capture):
    cap = warpface.read_capture(small_capture[0])
    s = TrackSettings(device=device, seed=4, insertion=InsertionSettings(iterations=1, candidates=500))
    a, b = warpface.track(cap, s), warpface.track(cap, s)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.keypoints.positions, b.keypoints.positions)


def test_vertex_normals_match_an_area_weighted_reference_and_repeat_exactly(device):
    import trimesh

    from warpface.geometry import vertex_normals
    m = trimesh.creation.icosphere(subdivisions=3)
    rng = np.random.default_rng(3)
    P = np.stack([m.vertices * s + rng.normal(0, 0.01, m.vertices.shape) for s in (1.0, 2.0)]).astype(np.float32)
    got = vertex_normals(P, m.faces, device=device)
    for t in range(2):
        c = P[t][m.faces].astype(np.float64)
        fn = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])                     # twice the area, along the normal
        ref = np.zeros((len(P[t]), 3))
        for k in range(3):
            np.add.at(ref, m.faces[:, k], fn)
        ref /= np.linalg.norm(ref, axis=1, keepdims=True)
        assert np.abs(got[t] - ref).max() < 1e-5
        assert (np.einsum("ij,ij->i", got[t], m.vertices) > 0.9).all()          # outward on the sphere
    assert np.array_equal(got, vertex_normals(P, m.faces, device=device))        # no atomics: the same bits


def test_landmark_smoothing_approximates_a_wrong_landmark_instead_of_passing_through_it(device, small_capture):
    """One landmark displaced 4 mm in one frame (a detector's miss): the exact fit drags the skin around it along;
    with landmark smoothing the deformation follows that landmark less, and the other frames stay accurate.
    """
    from warpface.settings import RBFSettings
    cap = warpface.read_capture(small_capture[0])
    k, t = 5, 3
    clean = cap.keypoints.copy()
    d = np.linalg.norm(cap.scans[cap.reference] - clean[cap.reference, k], axis=1)
    near = d <= np.sort(d)[20]                                                 # the skin around that landmark
    miss = clean.copy()
    miss[t, k] += np.array([4.0 / cap.mm_per_unit, 0.0, 0.0], np.float32)
    pull, err = {}, {}
    for lam in (0.0, 5.0):
        s = TrackSettings(device=device, temporal=TemporalSettings(sigma_frames=0.0), surface_projection=False,
                          rbf=RBFSettings(landmark_smoothing=lam), insertion=InsertionSettings(iterations=0))
        runs = []
        for k_frames in (clean, miss):
            cap.keypoints = k_frames
            runs.append(warpface.track(cap, s))
        pull[lam] = (runs[1].points[t, near, 0] - runs[0].points[t, near, 0]).mean() * cap.mm_per_unit
        err[lam] = _true_error(runs[0], small_capture[1], 0)
    cap.keypoints = clean
    assert pull[0.0] > 1.0 and pull[5.0] < 0.6 * pull[0.0], pull                # mm towards the miss
    assert err[5.0] < 1.5 * err[0.0] + 0.05, err                                # clean landmarks: still tracks
    with pytest.raises(ValueError):
        RBFSettings(landmark_smoothing=-1.0)


def test_paper_variant_runs_and_differs(device, small_capture):
    cap = warpface.read_capture(small_capture[0])
    paper = TrackSettings(device=device, temporal=TemporalSettings(sigma_frames=0),
                          head_motion=HeadMotionSettings(enabled=False),
                          rbf=RBFSettings(kernel="paper", mode="paper", smoothing=0.0),
                          insertion=InsertionSettings(iterations=0))
    ours = TrackSettings(device=device, insertion=InsertionSettings(iterations=0))
    rp, ro = warpface.track(cap, paper), warpface.track(cap, ours)
    assert ro.iterations[0].mean_mm < rp.iterations[0].mean_mm


def test_pruned_landmarks_stay_in_the_output(device, small_capture):
    cap = warpface.read_capture(small_capture[0])
    r = warpface.track(cap, TrackSettings(device=device, insertion=InsertionSettings(iterations=2, candidates=800,
                                                                                     keep_landmarks=False)))
    lm = [i for i, o in zip(r.keypoints.ids, r.keypoints.origin) if o == "landmark"]
    assert sorted(lm) == list(cap.keypoint_ids)
    assert np.isfinite(r.keypoints.positions).all()


@pytest.mark.parametrize("chunk", [1, 2, 4])
def test_streaming_in_chunks_of_frames_gives_the_same_result(small_capture, device, chunk):
    """frames_per_chunk keeps one chunk of scans on the device at a time; the tracking must not change."""
    import warpface
    from warpface.settings import InsertionSettings, TrackSettings
    path, _ = small_capture
    cap = warpface.read_capture(path)
    ins = InsertionSettings(iterations=2, candidates=600)
    whole = warpface.track(cap, TrackSettings(device=device, insertion=ins))
    streamed = warpface.track(cap, TrackSettings(device=device, insertion=ins, frames_per_chunk=chunk))
    assert streamed.keypoints.positions.shape == whole.keypoints.positions.shape
    np.testing.assert_allclose(streamed.points, whole.points, atol=2e-5)
    np.testing.assert_allclose(streamed.error, whole.error, atol=2e-5)
    assert [r.keypoints for r in streamed.iterations] == [r.keypoints for r in whole.iterations]


def test_keypoint_low_pass_in_the_head_frame_does_not_lag_a_turning_head():
    from warpface.keypoints import KeyPointSet
    from warpface.temporal import lowpass, lowpass_in_head
    rng = np.random.default_rng(0)
    T, M = 15, 20
    times = np.arange(T, dtype=float)
    ang = np.radians(12.0) * np.sin(np.linspace(0, np.pi, T)) ** 2       # a head turn and back
    R = np.stack([[[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]] for a in ang])
    t = np.stack([[0.5 * np.sin(a), 0.0, 0.0] for a in ang])
    base = rng.normal(0, 5.0, (M, 3))
    truth = np.einsum("tij,mj->tmi", R, base) + t[:, None]
    noisy = truth + rng.normal(0, 0.05, truth.shape)
    kp = KeyPointSet(noisy[0].copy(), noisy.copy(), np.ones((T, M), bool), np.arange(M), ["landmark"] * M)
    world = lowpass(kp, 2.0, times, 0)
    head = lowpass_in_head(kp, R, t, 2.0, times, 0)
    err = lambda k: np.linalg.norm(k.frames[1:] - truth[1:], axis=-1).mean()   # noqa: E731
    assert err(head) < 0.6 * err(kp)           # the noise is smoothed away...
    assert err(head) < 0.5 * err(world)        # ...without the lag that world-frame smoothing has on a turn
    assert err(lowpass_in_head(kp, R, t, 2.0, times, 0, degree=2)) < 0.7 * err(kp)      # the local quadratic too


def test_patch_cap_bounds_the_registered_patches(device, small_capture, monkeypatch):
    import warpface.insertion as ins
    from warpface.insertion import refine_candidates
    from warpface.nearest import FrameIndex
    cap = warpface.read_capture(small_capture[0])
    F0 = np.asarray(cap.scans[0], np.float32)
    ref, scans = PointIndex(F0, device=device), FrameIndex(cap.scans, device=device)
    picked = np.arange(5) * (len(F0) // 5)
    seen = {}
    make = ins.patch_pairs

    def spy(src, src_patch, m, tgt, tgt_patch, n, **colours):
        seen["m"], seen["n"] = int(np.max(m)), int(np.max(n))
        assert src.shape[0] == m.sum() and tgt.shape[0] == n.sum()
        return make(src, src_patch, m, tgt, tgt_patch, n, **colours)

    monkeypatch.setattr(ins, "patch_pairs", spy)
    s = RegistrationSettings(patch_points=(10, 20))
    pos, valid = refine_candidates(picked, ref, scans, np.stack([F0] * cap.frames), 0, InsertionSettings(), s,
                                   0.3 * float(np.ptp(F0, 0).max()))
    assert 8 <= seen["m"] <= 10 and 8 <= seen["n"] <= 20
    assert pos.shape == (cap.frames, 5, 3) and np.isfinite(pos).all()
    np.testing.assert_array_equal(pos[0], F0[picked])


def test_refine_settings_reject_bad_values():
    for bad in (dict(sigmas=()), dict(sigmas=(0.1, 0.0)), dict(iterations=0), dict(patch_points=(3, 12)),
                dict(min_inliers=1.5), dict(stiffness=-0.1), dict(coarse=0.5), dict(coarse=-1.0)):
        with pytest.raises(ValueError):
            RegistrationSettings(**bad)
    assert RegistrationSettings(sigmas=[0.2, 0.1]).sigmas == (0.2, 0.1)
    assert RegistrationSettings(patch_points="100").patch_points == (100, 400)


def test_an_estimate_on_the_device_picks_and_places_as_its_host_copy_does(device, small_capture, monkeypatch):
    """While every frame is resident, an estimate keeps its points and error field on the device: the candidates
    picked from the device error field and the patches registered from the device points are those of the host
    copies, bit for bit, and the host copies are the device arrays' values.
    """
    from warpface.insertion import refine_candidates
    from warpface.tracking import Tracker
    cap = warpface.read_capture(small_capture[0])
    tr = Tracker(cap, TrackSettings(device=device))
    landmarks = tr.initial_keypoints()
    tr.split_lips(landmarks)
    _, _, kp, est = tr.choose_deformation(landmarks)
    assert est.device_points is not None and est._points is None          # nothing copied back yet
    np.testing.assert_array_equal(est.points, est.device_points.numpy())
    np.testing.assert_array_equal(est.error.reshape(-1), est.device_error.numpy())
    import warpface.insertion as ins
    means, gather = [], ins._neighbourhood
    monkeypatch.setattr(ins, "_neighbourhood", lambda index, values, *a: means.append(values) or gather(index, values, *a))
    s = InsertionSettings(candidates=300, max_new=8)
    radius = s.radius_mm / cap.mm_per_unit
    eligible = np.ones(tr.N, bool)
    on_host = select_candidates(tr.ref_index, est.error, eligible, tr.ref, s, radius, np.random.default_rng(2))
    on_device = select_candidates(tr.ref_index, est.device_error, eligible, tr.ref, s, radius,
                                  np.random.default_rng(2))
    np.testing.assert_array_equal(means[0], means[1])                 # each point's mean error over the frames
    np.testing.assert_array_equal(on_host[0], on_device[0])
    assert on_host[1] == on_device[1] and len(on_host[0]) > 0
    placed = [refine_candidates(on_host[0], tr.ref_index, tr.scan_index, deformed, tr.ref, s,
                                RegistrationSettings(), radius) for deformed in (est.points, est.device_points)]
    np.testing.assert_array_equal(placed[0][0], placed[1][0])
    np.testing.assert_array_equal(placed[0][1], placed[1][1])


def _bumped_plane(rng, n, shift):
    """(n, 3) samples of a flat patch with two ridges along y, 1.8 units either side of the origin, moved by ``shift`` (3,)."""
    u = rng.uniform(-4.0, 4.0, (n, 2))
    z = 0.5 * (np.exp(-((u[:, 0] - 1.8) ** 2) / 0.25) + np.exp(-((u[:, 0] + 1.8) ** 2) / 0.25))
    return (np.c_[u, z] + shift).astype(np.float32)


@pytest.mark.parametrize("coarse", [0.0, 2.5])
def test_coarse_patch_sees_the_shape_that_a_sliding_patch_cannot(device, coarse):
    from warpface.insertion import refine_candidates
    from warpface.nearest import FrameIndex
    rng = np.random.default_rng(5)
    shift = np.array([0.3, 0.0, 0.0])
    F0 = _bumped_plane(rng, 20000, np.zeros(3))
    scans = [F0, _bumped_plane(rng, 20000, shift)]      # the skin slid along itself; the bump moved with it
    picked = np.array([int(np.argmin(np.linalg.norm(F0[:, :2], axis=1)))])
    s = RegistrationSettings(coarse=coarse)
    pos, valid = refine_candidates(picked, PointIndex(F0, device=device), FrameIndex(scans, device=device),
                                   np.stack([F0, F0]), 0, InsertionSettings(), s, 1.0)
    err = np.linalg.norm(pos[1, 0] - (F0[picked[0]] + shift))
    assert valid.all()
    if coarse:
        assert err < 0.1              # the wide patch holds the bump and follows it
    else:
        assert err > 0.2              # flat within R: nothing tells the patch it slid (why coarse exists)


def test_held_back_landmarks_see_key_points_that_pull_the_deformation_away(small_capture):
    """InsertionSettings.holdout: the deformation fitted without the held-back landmarks misses them by more when
    wrong key points are added beside them, and an iteration that does so is undone.
    """
    from warpface.tracking import Tracker
    cap = warpface.read_capture(small_capture[0])
    tr = Tracker(cap, TrackSettings(device="cpu", insertion=InsertionSettings(holdout=0.2)))
    kp = tr.initial_keypoints()
    _, _, lm, est = tr.choose_deformation(kp)
    held = tr.held_landmarks(lm)
    assert 0 < len(held) < lm.count
    base = tr.held_error(lm, lm, held)
    # key points next to the held-back landmarks, moved 5 mm the wrong way in every frame after the reference
    h = np.flatnonzero(np.isin(lm.ids, held))
    ref = lm.ref[h] + 0.05
    frames = lm.frames[:, h] + 0.05
    frames[1:] += np.array([0.5, 0.0, 0.0])
    bad = lm.extend(ref, frames, np.ones((cap.frames, len(h)), bool))
    assert tr.held_error(bad, lm, held) > 1.5 * base
    off = Tracker(cap, TrackSettings(device="cpu", insertion=InsertionSettings(holdout=0.0)))
    assert len(off.held_landmarks(lm)) == 0 and off.held_error(lm, lm, np.zeros(0, np.int64)) == 0.0


def test_automatic_head_motion_keeps_the_estimate_that_fits_the_scans_best(small_capture):
    """HeadMotionSettings.estimate 'auto': the scan's, the landmarks' or no head motion, whichever leaves the
    deformed reference nearest every frame's scan; the run says which, with each one's error.
    """
    import re
    cap = warpface.read_capture(small_capture[0])
    s = TrackSettings(device="cpu", head_motion=HeadMotionSettings(estimate="auto"),
                      insertion=InsertionSettings(iterations=0))
    r = warpface.track(cap, s)
    note = next(n for n in r.notes if n.startswith("deformation:"))
    errs = {k: float(v) for k, v in re.findall(r"head motion (\w+): RBF [^,]*, scan error ([0-9.]+)", note)}
    assert set(errs) == {"scan", "landmarks", "off"}
    chosen = re.match(r"deformation: head motion (\w+)", note).group(1)
    assert errs[chosen] == min(errs.values())
    assert (r.head is None) == (chosen == "off")


def test_the_jaw_plane_lies_at_the_lower_lip_and_faces_the_brows(small_capture):
    # --head-motion-jaw-fade-mm: landmarks without the jaw contour leave the skin below the lower lip out of the
    # head-motion fit; the plane comes from the iBUG lower lip, mouth and brows, and not from another numbering
    from warpface.keypoints import KeyPointSet
    from warpface.tracking import Tracker
    cap = warpface.read_capture(small_capture[0])
    tracker = Tracker(cap, TrackSettings(device="cpu"))
    ids = np.arange(17, 68)                                   # the inner 51: no contour
    ref = np.zeros((len(ids), 3))
    ref[(ids >= 17) & (ids <= 26), 1] = 5.0                   # brows
    ref[ids >= 48, 1] = -3.0                                  # mouth
    ref[(ids >= 55) & (ids <= 59), 1] = -4.0                  # lower outer lip
    ref[:, 0] = np.where(ids % 2, 1.0, -1.0)                  # each group centred on x = 0
    kp = KeyPointSet.from_landmarks(np.repeat(ref[None], cap.frames, 0), ids, cap.reference)
    origin, up, fade = tracker.jaw_plane(kp, 1.5)
    assert np.isclose(origin[1], -4.0) and np.allclose(up, [0.0, 1.0, 0.0]) and fade == 1.5
    assert tracker.jaw_plane(KeyPointSet.from_landmarks(np.repeat(ref[None], cap.frames, 0), ids + 100,
                                                        cap.reference), 1.5) is None


def test_the_final_snap_onto_fitted_planes_leaves_the_scanner_noise_behind(device, sample, tmp_path):
    # a noisy scan (0.05 units, 0.5 mm, of noise): snapped onto the nearest scan point's own tangent plane a tracked
    # point takes that point's noise; onto the plane fitted to its neighbours it lands nearer the skin itself,
    # measured as the distance to a dense noise-free sampling of each frame's surface (the same motion)
    from scipy.spatial import cKDTree
    cap_dict = sample.build_capture(points=6000, frames=4, seed=11, noise_cm=0.05, outliers=0.0)
    clean = sample.build_capture(points=200000, frames=4, seed=12, noise_cm=0.0, outliers=0.0)["scans"]
    p = str(tmp_path / "noisy.usdc")
    sample.write_capture(p, cap_dict)
    cap = warpface.read_capture(p)
    off_surface = {}
    for plane in ("fitted", "nearest"):
        s = TrackSettings(device=device, projection_plane=plane, insertion=InsertionSettings(iterations=0))
        res = warpface.track(cap, s)
        off_surface[plane] = np.mean([np.median(cKDTree(clean[t]).query(res.points[t])[0]) for t in (1, 2, 3)])
    assert off_surface["fitted"] < 0.75 * off_surface["nearest"], off_surface


def test_landmarks_stay_as_given_where_their_patches_registration_slides(device, sample, tmp_path, monkeypatch):
    # the skin slides over a still face (drawn sideways over its bones): the scan never moves, the landmarks (3 mm
    # of noise) move with the skin. Patches whose registration sticks to the still geometry (each one's reference
    # place in every frame) lower the scan error, but they lose the motion: the landmarks left out of the
    # deformation see that, so 'auto' keeps the landmarks as given, while a fixed weight, judged by the scan error
    # alone, takes the registration and tracks worse
    import warpface.tracking as tracking
    rng = np.random.default_rng(31)
    ts = np.linspace(0.0, 1.0, 6)
    shift = 0.1 * np.sin(np.pi * ts) ** 2                   # in u: up to 0.7 cm along the skin
    scans, kps, uv0 = [], [], None
    for f in range(len(ts)):
        uv = rng.uniform(-1, 1, (5000, 2))
        uv = uv[(uv[:, 0] ** 2 / 0.9 + uv[:, 1] ** 2) < 1.0]
        uv0 = uv if uv0 is None else uv0
        scans.append((sample.surface(uv[:, 0], uv[:, 1]) + rng.normal(scale=0.01, size=(len(uv), 3))).astype(np.float32))
        k = sample.KEYPOINT_UV + [shift[f], 0.0]
        kps.append((sample.surface(k[:, 0], k[:, 1]) + rng.normal(scale=0.3, size=(len(k), 3))).astype(np.float32))
    truth = np.stack([sample.surface(uv0[:, 0] + d, uv0[:, 1]) for d in shift]).astype(np.float32)
    cap_dict = dict(scans=scans, keypoints=np.stack(kps), truth=truth)
    p = str(tmp_path / "slide.usdc")
    sample.write_capture(p, cap_dict)
    cap = warpface.read_capture(p)

    def stuck(picked, ref_index, scan_index, deformed, *a, **kw):
        F0 = ref_index.points_np[picked].astype(np.float64)
        return np.broadcast_to(F0, (deformed.shape[0],) + F0.shape).copy(), np.ones((deformed.shape[0], len(picked)), bool)

    monkeypatch.setattr(tracking, "refine_candidates", stuck)
    res = {mode: warpface.track(cap, TrackSettings(device=device, insertion=InsertionSettings(
        iterations=0, landmark_registration=mode))) for mode in ("auto", 1.0, "off")}
    errors = {m: _true_error(r, cap_dict, 0) for m, r in res.items()}
    notes = {m: [n for n in r.notes if n.startswith("landmarks")] for m, r in res.items()}
    assert any(n.startswith("landmarks blended") for n in notes[1.0]), notes
    assert errors[1.0] > 1.1 * errors["off"], errors
    assert any(n.startswith("landmarks kept as given") and "left out" in n for n in notes["auto"]), notes
    np.testing.assert_array_equal(res["auto"].points, res["off"].points)


def test_noisy_landmarks_lean_on_their_patches_registration_and_exact_ones_stay(device, sample, tmp_path):
    # 3 mm of detector noise on every landmark: blended with the registration of its reference patch, each
    # landmark follows the skin better and the tracking error falls; exact landmarks keep most of their weight
    errors, notes = {}, {}
    for noise in (0.3, 0.0):
        cap_dict = sample.build_capture(points=5000, frames=6, seed=21, keypoint_noise_cm=noise, outliers=0.0)
        p = str(tmp_path / f"lm{noise}.usdc")
        sample.write_capture(p, cap_dict)
        cap = warpface.read_capture(p)
        for mode in ("auto", "off"):
            s = TrackSettings(device=device, insertion=InsertionSettings(iterations=0, landmark_registration=mode))
            res = warpface.track(cap, s)
            errors[noise, mode] = _true_error(res, cap_dict, 0)
            notes[noise, mode] = [n for n in res.notes if n.startswith("landmarks")]
    assert errors[0.3, "auto"] < 0.9 * errors[0.3, "off"], errors
    assert errors[0.0, "auto"] < 1.05 * errors[0.0, "off"], errors
    assert notes[0.3, "off"] == [] and len(notes[0.3, "auto"]) == 1
    import re
    weight = {n: float(re.search(r"weight (\d\.\d+)", notes[n, "auto"][0]).group(1)) for n in (0.3, 0.0)}
    assert weight[0.3] > 0.7 and weight[0.0] < weight[0.3], (weight, notes)
    with pytest.raises(ValueError, match="weight"):
        InsertionSettings(landmark_registration=1.5)
    assert InsertionSettings(landmark_registration="off").landmark_registration == 0.0


def _textured(cap_dict):
    """A warpface.Capture of a procedural sample with its skin pattern as per-point colours (the sample's
    skin_luminance at each point's surface coordinates: it moves with the skin; the outliers' are random).
    """
    T = len(cap_dict["scans"])
    return warpface.Capture(path="textured", scan_prim="/Capture/scan", keypoints_prim="/Capture/landmarks",
                            times=np.arange(T, dtype=np.float64), scans=cap_dict["scans"],
                            keypoints=cap_dict["keypoints"], keypoint_ids=np.arange(cap_dict["keypoints"].shape[1]),
                            colours=cap_dict["colours"])


def test_a_textured_capture_places_the_skin_closer_with_its_colours(device, sample):
    import dataclasses
    cap_dict = sample.build_capture(points=4000, frames=6, seed=3)
    cap = _textured(cap_dict)
    s = TrackSettings(device=device)
    with_colour = _true_error(warpface.track(cap, s), cap_dict, 0)
    without = _true_error(warpface.track(dataclasses.replace(cap, colours=None), s), cap_dict, 0)
    # the geometry lets the patches slide along the smooth surface; the pattern that moves with it does not
    assert with_colour < 0.75 * without
    # a colour weight of 0 without the colour flow is the untextured run, the same floats
    off = warpface.track(cap, TrackSettings(device=device, registration=RegistrationSettings(colour=0.0),
                                            colour_flow=ColourFlowSettings(iterations=0)))
    plain = warpface.track(dataclasses.replace(cap, colours=None), s)
    np.testing.assert_array_equal(off.points, plain.points)


def test_the_colour_flow_moves_the_textured_skin_closer(device, sample):
    import dataclasses
    cap_dict = sample.build_capture(points=4000, frames=6, seed=3)
    cap = _textured(cap_dict)
    flowed = warpface.track(cap, TrackSettings(device=device))
    still = warpface.track(cap, TrackSettings(device=device, colour_flow=ColourFlowSettings(iterations=0)))
    # the flow starts where the snap left the points and moves them along the skin only
    assert flowed.iterations[-1].stage == "colour flow" and still.iterations[-1].stage == "surface projection"
    assert any("colour flow" in n for n in flowed.notes) and not any("colour flow" in n for n in still.notes)
    e_flow, e_still = _true_error(flowed, cap_dict, 0), _true_error(still, cap_dict, 0)
    assert e_flow < 0.97 * e_still, (e_flow, e_still)      # about 5 % off on this sparse sample (3 mm between points)
    # without colours there is nothing to flow by: the run ends at the snap
    plain = warpface.track(dataclasses.replace(cap, colours=None), TrackSettings(device=device))
    assert plain.iterations[-1].stage == "surface projection"


def test_colours_that_do_not_match_the_scans_are_refused(sample):
    import dataclasses
    cap = _textured(sample.build_capture(points=1500, frames=3, seed=2))
    bad = dataclasses.replace(cap, colours=[c[:-1] for c in cap.colours])
    with pytest.raises(warpface.WarpfaceError, match="colours at frame 0 have shape"):
        warpface.track(bad, TrackSettings(device="cpu"))


def test_a_textured_capture_streamed_in_chunks_gives_the_same_result(device, sample):
    # the colours follow the scans through the chunks: each chunk's patches see their own frames' colours
    cap = _textured(sample.build_capture(points=3000, frames=5, seed=4))
    ins = InsertionSettings(iterations=2, candidates=600)
    whole = warpface.track(cap, TrackSettings(device=device, insertion=ins))
    streamed = warpface.track(cap, TrackSettings(device=device, insertion=ins, frames_per_chunk=2))
    np.testing.assert_allclose(streamed.points, whole.points, atol=2e-5)
    assert [r.keypoints for r in streamed.iterations] == [r.keypoints for r in whole.iterations]


def test_carried_points_follow_the_run_and_its_colour_flow(device, sample):
    # a template's vertices are carried by the run's last deformation, snap and colour flow: the reference
    # frame's own points carried land where the run put them
    cap = _textured(sample.build_capture(points=3000, frames=4, seed=4))
    tracker = warpface.Tracker(cap, TrackSettings(device=device, insertion=InsertionSettings(iterations=1,
                                                                                             candidates=600)))
    res = tracker.run()
    assert res.iterations[-1].stage == "colour flow"
    points, error = tracker.carry(cap.scans[cap.reference])
    np.testing.assert_allclose(points, res.points, atol=2e-5)
    np.testing.assert_allclose(error, res.error, atol=2e-5)


@pytest.mark.parametrize("mode", ["full", "normal", "auto-noise", "auto-sliding"])
def test_key_points_keep_the_registrations_sliding_only_where_it_is_more_than_its_noise(small_capture, mode,
                                                                                       monkeypatch):
    """InsertionSettings.sliding: 'full' keeps each registration's shift; 'normal' keeps its part along the scan's
    normal; 'auto' does the same as 'normal' when the registrations slide along the skin no more than they do on
    the still reference scan, and as 'full' when they slide more.
    """
    import warpface.tracking as tracking
    from warpface.tracking import Tracker
    cap = warpface.read_capture(small_capture[0])
    setting = mode.split("-")[0]
    tr = Tracker(cap, TrackSettings(device="cpu", insertion=InsertionSettings(sliding=setting)))
    if setting == "auto":
        still = 10.0 if mode == "auto-noise" else 1e-4      # stage units: far more, or far less, than the shift
        monkeypatch.setattr(tracking.StillSurfaceTest, "slide", lambda self, *a: still)
    picked = np.arange(0, tr.N, tr.N // 20)[:20]
    deformed = np.stack([tr.F0] * tr.T).astype(np.float32)
    start = deformed[:, picked].astype(np.float64)
    rng = np.random.default_rng(3)
    pos = start + rng.normal(scale=0.05, size=start.shape)
    pos[tr.ref] = start[tr.ref]
    before = pos.copy()
    valid = np.ones(pos.shape[:2], bool)
    figures = tr.keep_sliding(picked, pos, valid, deformed, 0.5)
    others = tr.others
    _, idx = tr.scan_index.nearest(before[others].reshape(-1, 3), np.repeat(others, len(picked)))
    n = tr.scan_index.normals_np()[idx].reshape(start[others].shape)
    shift = pos[others] - start[others]
    along = (shift * n).sum(-1, keepdims=True) * n
    if mode in ("full", "auto-sliding"):
        np.testing.assert_array_equal(pos, before)
    else:
        np.testing.assert_allclose(shift, along, atol=1e-6)                 # no tangential part left
        np.testing.assert_allclose(along, ((before[others] - start[others]) * n).sum(-1, keepdims=True) * n,
                                   atol=1e-6)                             # the normal part as it was
        assert np.abs(before[others] - pos[others]).max() > 0.01
    np.testing.assert_array_equal(pos[tr.ref], start[tr.ref])
    assert ("slid_mm" in figures) == (mode != "full") and ("still_mm" in figures) == setting.startswith("auto")


def test_the_still_surface_test_sees_a_flat_patch_slide_and_a_shaped_one_hold(device):
    """StillSurfaceTest: the same registration slides further along a flat surface than along one whose bumps
    (about the patch's size) hold it, at the same point density.
    """
    from warpface.insertion import StillSurfaceTest
    rng = np.random.default_rng(8)
    u = rng.uniform(-6.0, 6.0, (6000, 2))
    flat = np.c_[u, np.zeros(len(u))].astype(np.float32)
    bumps = np.c_[u, 0.4 * np.sin(1.6 * u[:, 0]) * np.sin(1.6 * u[:, 1])].astype(np.float32)
    picks = np.c_[rng.uniform(-2.5, 2.5, (30, 2)), np.zeros(30)]
    slide = {}
    for name, P in (("flat", flat), ("bumps", bumps)):
        q = picks.copy()
        q[:, 2] = 0.0 if name == "flat" else 0.4 * np.sin(1.6 * q[:, 0]) * np.sin(1.6 * q[:, 1])
        slide[name] = StillSurfaceTest(P, device=device).slide(q, InsertionSettings(), RegistrationSettings(), 2.0)
    assert slide["flat"] > 1.6 * slide["bumps"], slide
    assert 0.0 < slide["bumps"] < 0.06
