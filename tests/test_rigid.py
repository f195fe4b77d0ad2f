import numpy as np

from warpface.nearest import FrameIndex
from warpface.rigid import _rotvec, head_motion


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
    R = _rotvec(np.radians([1.0, 3.0, 0.5]))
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
