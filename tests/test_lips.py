import numpy as np
import pytest
from support import crossed_lips

from warpface.lips import LipSplit
from warpface.rbf import deform, deform_framed, evaluate_numpy, fit_rbf
from warpface.settings import RBFSettings


def _mouth():
    """IBUG ids 8 (chin), 27 (nose bridge) and the inner lips 60-67 of a closed mouth in the z = 0 plane, cm;
    the upper inner lip (61-63) and the lower one (65-67) touch (0.02 cm apart).
    """
    pos = {8: (0.0, -4.0, 0.0), 27: (0.0, 4.0, 0.0), 60: (-2.5, 0.0, 0.0), 64: (2.5, 0.0, 0.0)}
    for k, x in zip((61, 62, 63), (-1.2, 0.0, 1.2)):
        pos[k] = (x, 0.01, 0.0)
    for k, x in zip((67, 66, 65), (-1.2, 0.0, 1.2)):
        pos[k] = (x, -0.01, 0.0)
    ids = np.array(sorted(pos))
    return np.array([pos[i] for i in ids], np.float64), ids


def test_side_is_signed_across_the_slit_and_fades_away_from_the_mouth():
    L, ids = _mouth()
    lips = LipSplit(L, ids, depth=1.0, reach=1.0)
    s = lips.side(np.array([[0.0, 0.5, 0.0], [0.0, -0.5, 0.0], [1.0, 0.3, 0.0], [0.0, 6.0, 0.0], [6.0, 0.3, 0.0],
                            [-2.5, 0.0, 0.0]]))
    assert s[0] > 0.75 and s[1] < -0.75 and s[2] > 0.75          # above, below, above near a corner
    assert s[3] == 0.0 and s[4] == 0.0                            # far above the mouth, far beyond a corner
    assert abs(s[5]) < 1e-9                                       # on the slit at a corner
    # the lips part most at the middle and not at the corners, where they join
    mid, corner = lips.side(np.array([[0.0, 0.5, 0.0], [2.3, 0.5, 0.0]]))
    assert mid > 0.75 and 0 < corner < 0.5 * mid
    np.testing.assert_allclose(lips.coordinate(np.array([[0.0, 0.5, 0.0]])), s[:1])
    assert LipSplit.from_keypoints(L[:-1], ids[:-1], depth=1.0, reach=1.0) is None   # lip_inner 67 missing
    assert LipSplit.from_keypoints(L, ids, depth=0.0, reach=1.0) is None             # switched off


def test_normals_pick_the_lip_where_the_lips_touch():
    # a template's inner lips cross at the contact: a vertex just below the slit may belong to the upper lip
    # (whose inner surface faces down); away from the slit the position decides whatever the normal says
    L, ids = _mouth()
    lips = LipSplit(L, ids, depth=1.0, reach=1.0)
    P = np.array([[0.0, -0.05, 0.0]] * 3 + [[0.0, -0.5, 0.0], [0.0, 0.05, 0.0]])
    N = np.array([[0, -1.0, 0], [0, 1.0, 0], [0, 0, 1.0], [0, -1.0, 0], [0, 1.0, 0]])
    s = lips.side(P, N)
    plain = lips.side(P)
    assert s[0] > 0.75 and s[1] < -0.75                 # upper inner lip below the slit, lower inner lip
    assert abs(s[2] - plain[2]) < 1e-12                 # a forward-facing normal says nothing
    assert s[3] < -0.75 and abs(s[3] - plain[3]) < 1e-12  # 5 mm below: the position decides
    assert s[4] < -0.75 and plain[4] > 0                # lower inner lip above the slit
    np.testing.assert_allclose(lips.coordinate(P, N), s)


def test_lip_coordinate_lets_touching_lips_part(device):
    # key points on the upper lip move up, on the lower lip down; a point just above the slit should follow
    # the upper lip. Plain 3-D distances average the two; the lip coordinate keeps them apart.
    L, ids = _mouth()
    rng = np.random.default_rng(0)
    upper = np.c_[rng.uniform(-2, 2, 30), rng.uniform(0.05, 1.0, 30), np.zeros(30)]
    lower = upper * np.array([1.0, -1.0, 1.0])
    K0 = np.concatenate([upper, lower])
    Kt = (K0 + np.where(K0[:, 1:2] > 0, 1.0, -1.0) * np.array([0.0, 0.4, 0.0]))[None]
    q = np.array([[0.3, 0.3, 0.0], [-0.5, -0.3, 0.0]])            # 3 mm above / below the slit, between key points
    lips = LipSplit(L, ids, depth=1.0, reach=1.0)
    s = RBFSettings(kernel="gaussian", width_mm=15.0)
    plain = fit_rbf(K0, Kt, np.ones((1, 60), bool), s, mm_per_unit=10.0)
    split = fit_rbf(K0, Kt, np.ones((1, 60), bool), s, mm_per_unit=10.0, src_lip=lips.coordinate(K0))
    d_plain = evaluate_numpy(plain, q, 0) - q
    d_split = evaluate_numpy(split, q, 0, point_lip=lips.coordinate(q)) - q
    want = np.array([0.4, -0.4])
    e_plain, e_split = np.abs(d_plain[:, 1] - want), np.abs(d_split[:, 1] - want)
    assert (e_plain > 0.1).all() and (e_split < 0.05).all() and (e_split < 0.3 * e_plain).all()
    # the Warp kernels take the same fourth coordinate as the float64 reference
    X = np.concatenate([q, rng.uniform(-3, 3, (500, 3))])
    ref = evaluate_numpy(split, X, 0, point_lip=lips.coordinate(X))
    got = deform(X, split, device=device, point_lip=lips.coordinate(X)).numpy()[0]
    assert np.abs(got - ref).max() < 1e-4
    got = deform_framed(X, np.zeros(len(X), np.int32), split, device=device, point_lip=lips.coordinate(X)).numpy()
    assert np.abs(got - ref).max() < 1e-4
    with pytest.raises(ValueError):
        RBFSettings(lip_split_mm=-1.0)


def test_lip_labels_follow_the_surface_where_the_lips_cross():
    from warpface.lips import lip_labels
    P, tris, lm, ids, truth = crossed_lips()
    lab = lip_labels(P, tris, lm, ids)
    inner = np.abs(P[:, 0]) < 1.9                          # away from the shared corners
    assert (lab[inner] == truth[inner]).all()
    # at the slit the position alone puts each free edge on the other lip; the labels keep it on its own
    L, mids = _mouth()
    lips = LipSplit(L, mids, depth=1.0, reach=1.0)
    edge = inner & (np.abs(P[:, 1]) < 0.2)
    by_pos, by_lab = lips.side(P[edge]), lips.side(P[edge], labels=lab[edge])
    assert (np.sign(by_pos) == -truth[edge]).all() and (np.sign(by_lab) == truth[edge]).all()
    # the labels outrank the normals; without labels (0) the normals still decide
    flipped = np.tile([0.0, 1.0, 0.0], (int(edge.sum()), 1)) * truth[edge][:, None]   # normals facing the wrong way
    assert (np.sign(lips.side(P[edge], flipped, lab[edge])) == truth[edge]).all()
    assert (np.sign(lips.side(P[edge], flipped, np.zeros(int(edge.sum())))) == -truth[edge]).all()
    assert lip_labels(P, tris, lm[:-1], ids[:-1]) is None   # lower outer lip 59 missing
