import numpy as np

from warpface.nearest import FrameIndex
from warpface.rigid import head_motion, kabsch, rotation


def _head(rng, n):
    """(n, 3) samples of an egg-shaped head with a nose, face towards +z (units ~ cm)."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * np.array([8.0, 11.0, 9.0])
    p[:, 2] += 2.0 * np.exp(-(p[:, 0] ** 2 + (p[:, 1] + 1.0) ** 2) / 4.0) * (d[:, 2] > 0)
    return p


def _expression(p, front):
    """The test's brow raise: the face (z > front) slides up and bulges forward, fading out over 3 units."""
    w = np.clip((p[:, 2] - front) / 3.0, 0.0, 1.0)[:, None]
    return p + w * np.array([0.0, 0.5, 0.2])


def test_weighting_the_skin_beyond_the_landmarks_keeps_an_expression_out_of_the_head_motion():
    rng = np.random.default_rng(4)
    F0 = _head(rng, 30000)
    R = rotation(np.radians([1.0, 3.0, 0.5]))
    t = np.array([0.2, -0.1, 0.15])
    F1 = _expression(_head(rng, 30000), 2.0) @ R.T + t       # an independent sampling of the moved head
    lm = F0[np.argsort(-F0[:, 2])[:400:10]]                  # 40 landmarks on the face
    K = np.stack([lm, _expression(lm, 2.0) @ R.T + t])
    index = FrameIndex([F0.astype(np.float32), F1.astype(np.float32)], device="cpu")
    back = F0[F0[:, 2] < -3]

    def err(reach):
        Rh, th = head_motion(index, F0.astype(np.float32), 0, K, np.ones(K.shape[:2], bool), keypoint_reach=reach)
        return np.linalg.norm(back @ Rh[1].T + th[1] - (back @ R.T + t), axis=1).mean()

    plain, far = err(0.0), err(6.0)
    assert far < 0.25 * plain           # the back of the head follows the skull, not the raised brow
    assert far < 0.01


def test_a_step_follows_the_numpy_gauss_newton_step_in_every_chunking(device, monkeypatch):
    # the point-to-plane terms and normal equations are summed on the device; one step must be the float64
    # Gauss-Newton step written out in numpy, and streaming the frames chunk by chunk must change nothing
    rng = np.random.default_rng(11)
    F0 = _head(rng, 6000)
    poses = [(np.eye(3), np.zeros(3))] + [(rotation(np.radians([0.7 * k, -1.2 * k, 0.4])), np.array([0.1, 0.05, -0.1]) * k)
                                          for k in (1, 2)]
    frames = [F0] + [_head(rng, 6000) @ R.T + t for R, t in poses[1:]]
    lm = F0[np.argsort(-F0[:, 2])[:400:10]]
    K = np.stack([lm] + [lm @ R.T + t + rng.normal(0, 0.05, lm.shape) for R, t in poses[1:]])
    valid = np.ones(K.shape[:2], bool)
    runs = []
    for chunk in (None, 1):
        index = FrameIndex([f.astype(np.float32) for f in frames], device=device, frames_per_chunk=chunk)
        runs.append(head_motion(index, F0.astype(np.float32), 0, K, valid, samples=800, iterations=1,
                                shared_after=None))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    # a GPU splits each frame's sums over lanes: any split gives the same step to rounding
    import warpface.rigid as rigid
    monkeypatch.setattr(rigid, "_sum_lanes", lambda dev: 7)
    split = head_motion(index, F0.astype(np.float32), 0, K, valid, samples=800, iterations=1, shared_after=None)
    assert np.abs(split[0] - runs[0][0]).max() < 1e-14 and np.abs(split[1] - runs[0][1]).max() < 1e-13

    src = F0.astype(np.float32)[np.random.default_rng(0).choice(len(F0), 800, replace=False)].astype(np.float64)
    normals = index.normals_np()
    for f in (1, 2):
        R0, t0 = kabsch(K[0], K[f])
        z = src @ R0.T + t0
        _, idx = index.nearest(z, np.full(len(z), f))
        y, nn = index.points_np[idx].astype(np.float64), normals[idx].astype(np.float64)
        r = ((z - y) * nn).sum(1)
        dist = np.linalg.norm(z - y, axis=1)
        w = (1.0 / (1.0 + (r / (2.0 * (np.median(np.abs(r)) + 1e-9))) ** 2) ** 2) * (dist <= 4.0 * (np.median(dist) + 1e-9))
        J = np.c_[np.cross(z, nn), nn]
        x = np.linalg.solve((J * w[:, None]).T @ J + 1e-9 * np.eye(6), -(J * w[:, None]).T @ r)
        dR = rotation(x[:3])
        assert np.abs(runs[0][0][f] - dR @ R0).max() < 1e-12
        assert np.abs(runs[0][1][f] - (dR @ t0 + x[3:])).max() < 1e-12
        assert np.abs(x[:3]).max() > 1e-4          # the step moved: a test of the terms, not of the start


def _open_jaw(p):
    """The test's open jaw: the front of the face below y = -2.5 moves down and forward, fading in over 2 units."""
    w = (np.clip((-2.5 - p[:, 1]) / 2.0, 0.0, 1.0) * np.clip(p[:, 2] / 2.0, 0.0, 1.0))[:, None]
    return p + w * np.array([0.0, -0.4, 0.3])


def test_the_skin_below_the_lip_stays_out_of_the_head_motion_without_the_jaw_contour(device):
    # landmarks without the jaw contour: the open jaw is far from all of them, so their distance weighting counts
    # it as skull; left out below the lower lip (jaw_plane), the fit follows the skull again
    rng = np.random.default_rng(4)

    def mask(p):                    # a face mask (no scalp, neck or ears): little rigid skin to outweigh the jaw
        return p[p[:, 2] > 1.0]

    F0 = mask(_head(rng, 40000))
    R = rotation(np.radians([1.0, 3.0, 0.5]))
    t = np.array([0.2, -0.1, 0.15])
    F1 = mask(_open_jaw(_head(rng, 40000))) @ R.T + t
    F1 = F1 + rng.normal(0, 0.03, F1.shape)                    # sensor noise
    face = F0[F0[:, 1] > -1.0]
    lm = face[rng.choice(len(face), 40, replace=False)]        # 40 landmarks above the lip: no contour
    K = np.stack([lm, lm @ R.T + t])
    index = FrameIndex([F0.astype(np.float32), F1.astype(np.float32)], device=device)
    upper = F0[F0[:, 1] > 0.0]

    def err(**kw):
        Rh, th = head_motion(index, F0.astype(np.float32), 0, K, np.ones(K.shape[:2], bool), keypoint_reach=6.0,
                             **kw)
        return np.linalg.norm(upper @ Rh[1].T + th[1] - (upper @ R.T + t), axis=1).mean()

    reach, plane = err(), err(jaw_plane=([0.0, -2.5, 0.0], [0.0, 1.0, 0.0], 1.0))
    assert plane < 0.25 * reach and plane < 0.05, (reach, plane)


def _scalp(p, amp):
    """The test's scalp: the top of the head (y > 5) bulges up and slides back by amp units, fading in over 3."""
    w = np.clip((p[:, 1] - 5.0) / 3.0, 0.0, 1.0)[:, None]
    return p + amp * w * np.array([0.0, 0.5, -0.3])


def test_shared_weights_keep_skin_that_moves_in_some_frames_out_of_every_frame():
    rng = np.random.default_rng(7)
    F0 = _head(rng, 20000)
    amps = [0.0, 0.1, 0.2, 0.4, 1.0]
    poses = [(rotation(np.radians([0.5 * k, -1.0 * k, 0.3 * k])), np.array([0.05, -0.02, 0.03]) * k) for k in range(5)]
    frames = [F0] + [_scalp(_head(rng, 20000), a) @ R.T + t + rng.normal(0, 0.03, (20000, 3))
                     for a, (R, t) in zip(amps[1:], poses[1:])]
    lm = F0[np.argsort(-F0[:, 2])[:400:10]]
    K = np.stack([lm @ R.T + t for R, t in poses])
    index = FrameIndex([f.astype(np.float32) for f in frames], device="cpu")
    skull = F0[F0[:, 1] < 4.0]

    def err(shared_after):
        Rh, th = head_motion(index, F0.astype(np.float32), 0, K, np.ones(K.shape[:2], bool), shared_after=shared_after)
        return np.array([np.linalg.norm(skull @ Rh[f].T + th[f] - (skull @ R.T + t), axis=1).mean()
                         for f, (R, t) in enumerate(poses)][1:])

    per_frame, shared = err(None), err(4)
    # where the scalp moves little, its residuals pass the per-frame robust weights and bias the fit; the frames
    # where it moves most flag it for all (without any scalp motion both give 0.009, the sampling floor)
    assert shared[:2].mean() < 0.7 * per_frame[:2].mean()
    assert shared.mean() < 0.75 * per_frame.mean()


def test_landmark_head_motion_is_robust_to_the_expression():
    """The robust landmark fit recovers the head's rigid motion although a quarter of the landmarks (a mouth) move
    with the expression.
    """
    from warpface.rigid import landmark_head_motion
    rng = np.random.default_rng(4)
    K0 = rng.uniform(-5, 5, (40, 3))
    a = 0.1
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([0.3, -0.2, 0.1])
    K1 = K0 @ R.T + t
    K1[:10] += rng.normal(scale=1.0, size=(10, 3))          # the expression
    Rs, ts = landmark_head_motion(np.stack([K0, K1]), np.ones((2, 40), bool), 0)
    assert np.allclose(Rs[0], np.eye(3)) and np.allclose(ts[0], 0.0)
    assert np.abs(Rs[1] - R).max() < 0.01 and np.abs(ts[1] - t).max() < 0.05
