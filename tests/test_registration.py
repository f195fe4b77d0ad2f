import numpy as np
import warp as wp
from warpface.kernels import gmm as _k

from warpface.registration import make_patch_pairs, register_rigid, rigid_cost_and_gradient
from warpface.rigid import rotation


def _surface(rng, n, r):
    """A bumpy skin-like patch: two blobs on a gentle bowl, sampled uniformly by area (approximately)."""
    u = rng.uniform(-r, r, (4 * n, 2))
    x, y = u[:, 0], u[:, 1]
    g1 = np.exp(-((x - 0.15) ** 2 + (y - 0.1) ** 2) / 0.04)
    g2 = np.exp(-((x + 0.2) ** 2 + (y + 0.15) ** 2) / 0.02)
    z = 0.2 * x ** 2 + 0.25 * g1 - 0.15 * g2
    pts = np.c_[u, z]
    return pts[np.linalg.norm(u, axis=1) < r][:n]


def _pairs(rng, P=6, noise=0.005, outliers=0, warp=0.0):
    src, tgt, truth = [], [], []
    for _ in range(P):
        x = _surface(rng, 300, 0.5)
        R = rotation(rng.normal(size=3) * 0.05)
        t = rng.normal(size=3) * 0.08
        y = _surface(rng, 1200, 1.0)
        y = y + warp * np.c_[np.zeros((len(y), 2)), np.sin(2 * y[:, 0]) * np.cos(2 * y[:, 1])]   # smooth non-rigid part
        y = y @ R.T + t + rng.normal(scale=noise, size=y.shape)
        if outliers:
            y = np.concatenate([y, rng.uniform(-1, 1, (outliers, 3))])
        src.append(x)
        tgt.append(y)
        truth.append((R, t))
    return src, tgt, truth


def _numpy_cost(src, tgt, R, t, sigma):
    z = src @ R.T + t
    d2 = ((z[:, None] - tgt[None]) ** 2).sum(-1)
    return -np.exp(-d2 / (4 * sigma ** 2)).sum() / (len(src) * len(tgt))


def test_cost_and_gradient_match_numpy_and_finite_differences(device):
    rng = np.random.default_rng(0)
    src, tgt, _ = _pairs(rng, P=3)
    pp = make_patch_pairs(src, tgt, device=device)
    R = np.stack([rotation(rng.normal(size=3) * 0.1) for _ in range(3)])
    t = rng.normal(size=(3, 3)) * 0.05
    sigma = 0.1
    c, gt, gw = rigid_cost_and_gradient(pp, R, t, sigma)
    ref = np.array([_numpy_cost(src[p].astype(np.float32).astype(np.float64), tgt[p].astype(np.float32).astype(np.float64),
                                R[p], t[p], sigma) for p in range(3)])
    assert np.allclose(c, ref, rtol=1e-4)
    h = 1e-4
    for k in range(3):
        e = np.eye(3)[k]
        fd_t = np.array([(_numpy_cost(src[p], tgt[p], R[p], t[p] + h * e, sigma) -
                          _numpy_cost(src[p], tgt[p], R[p], t[p] - h * e, sigma)) / (2 * h) for p in range(3)])
        fd_w = np.array([(_numpy_cost(src[p], tgt[p], rotation(h * e) @ R[p], t[p], sigma) -
                          _numpy_cost(src[p], tgt[p], rotation(-h * e) @ R[p], t[p], sigma)) / (2 * h) for p in range(3)])
        assert np.allclose(gt[:, k], fd_t, rtol=2e-3, atol=1e-7)
        assert np.allclose(gw[:, k], fd_w, rtol=2e-3, atol=1e-7)


def test_translation_gradient_matches_warp_tape(device):
    rng = np.random.default_rng(1)
    src, tgt, _ = _pairs(rng, P=2)
    pp = make_patch_pairs(src, tgt, device=device)
    R = np.tile(np.eye(3), (2, 1, 1))
    t = np.array([[0.02, -0.01, 0.03], [0.0, 0.04, -0.02]])
    _, gt, _ = rigid_cost_and_gradient(pp, R, t, 0.1)
    trans = wp.array(t.astype(np.float32), dtype=wp.vec3, device=device, requires_grad=True)
    rot = wp.array(R.astype(np.float32), dtype=wp.mat33, device=device)
    cost = wp.zeros(2, dtype=float, device=device, requires_grad=True)
    norm = wp.array((1.0 / (pp.m * pp.n)).astype(np.float32), dtype=float, device=device)
    sig = wp.array(np.full(2, 0.1, np.float32), dtype=float, device=device)
    tape = wp.Tape()
    with tape:
        wp.launch(_k.rigid_cost, dim=pp.src.shape[0], inputs=[pp.src, pp.src_patch, pp.tgt, pp.tgt_start, rot, trans, sig,
                                                               norm], outputs=[cost], device=device)
    tape.backward(grads={cost: wp.array(np.ones(2, np.float32), dtype=float, device=device)})
    assert np.allclose(trans.grad.numpy(), gt, rtol=1e-3, atol=1e-6)


def test_registration_recovers_rigid_offset_with_warp_noise_and_outliers(device):
    rng = np.random.default_rng(2)
    src, tgt, truth = _pairs(rng, P=6, noise=0.01, outliers=60, warp=0.01)
    pp = make_patch_pairs(src, tgt, device=device)
    R, t, inl = register_rigid(pp, (0.2, 0.1, 0.05, 0.03), iterations=8)
    err = np.array([np.linalg.norm(t[p] - truth[p][1]) for p in range(6)])
    start = np.array([np.linalg.norm(truth[p][1]) for p in range(6)])
    # the patch centre lands within ~5 % of the patch radius (0.5), far closer than where it started
    assert np.median(err) < 0.03
    assert (err < 0.05).all() and err.mean() < 0.3 * start.mean()
    assert (inl > 0.8).all()


def test_stiffness_keeps_sliding_but_follows_the_normal(device):
    rng = np.random.default_rng(3)
    src, tgt, truth = _pairs(rng, P=6, noise=0.005)
    pp = make_patch_pairs(src, tgt, device=device)
    _, t_free, _ = register_rigid(pp, (0.2, 0.1, 0.05), iterations=6)
    _, t_stiff, _ = register_rigid(pp, (0.2, 0.1, 0.05), iterations=6, stiffness=0.05)
    tz = np.array([tr[1][2] for tr in truth])
    # along the normal (z) the data wins; tangentially the prior holds the patch nearer its start
    assert np.abs(t_stiff[:, 2] - tz).mean() < 0.5 * np.abs(tz).mean()
    assert np.linalg.norm(t_stiff[:, :2], axis=1).mean() < np.linalg.norm(t_free[:, :2], axis=1).mean()


def test_cutoff_gauss_transform_matches_the_exact_sums(device):
    from warpface.registration import _stats
    rng = np.random.default_rng(4)
    src, tgt, truth = _pairs(rng, P=5, noise=0.01, outliers=30)
    pp = make_patch_pairs(src, tgt, device=device)
    R = np.stack([tr[0] for tr in truth])
    t = np.stack([tr[1] for tr in truth]) + rng.normal(scale=0.02, size=(5, 3))
    for sigma in (0.2, 0.05):
        sig = np.full(5, sigma)
        exact = _stats(pp, R, t, sig)
        cut = _stats(pp, R, t, sig, reach=3.0)
        # dropped pairs weigh below exp(-9) each: the moments agree to well under a percent
        for a, b in zip(exact[:4], cut[:4]):
            np.testing.assert_allclose(b, a, rtol=2e-3, atol=2e-3 * np.abs(a).max())
        np.testing.assert_array_equal(exact[4], cut[4])
        # and with a short reach they do not: the test can tell
        short = _stats(pp, R, t, sig, reach=0.5)
        assert np.abs(short[0] - exact[0]).max() > 0.05 * exact[0].max()
    R1, t1, _ = register_rigid(pp, (0.2, 0.1, 0.05), iterations=6, reach=None)
    R2, t2, _ = register_rigid(pp, (0.2, 0.1, 0.05), iterations=6)
    np.testing.assert_allclose(t2, t1, atol=2e-3)


def _numpy_register(pp, sigmas, iterations, accel, stiffness, reach=3.0):
    """The majorise-minimise loop of register_rigid written out in numpy (float64 Procrustes by LAPACK's SVD), on
    the moments of ``_stats``: the device loop must follow it step for step.
    """
    from warpface.registration import _stats

    def log_so3(R):
        th = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0))
        v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
        return v * np.where(th > 1e-9, th / (2 * np.sin(np.maximum(th, 1e-9))), 0.5)[:, None]

    P = pp.count
    m = np.maximum(pp.m, 1).astype(np.float64)
    S, s_sum = pp.src_outer.numpy(), pp.src_sum.numpy()

    def objective(W, R, t, a, sig):
        rss = (2 * np.trace(S, axis1=1, axis2=2) - 2 * np.einsum("pij,pji->p", R, S)
               + 2 * np.einsum("pi,pi->p", t, np.einsum("pij,pj->pi", R, s_sum) - s_sum) + m * (t * t).sum(1))
        return W - a * rss / (4 * sig * sig)

    R, t = np.tile(np.eye(3), (P, 1, 1)), np.zeros((P, 3))
    for s in sigmas:
        sig = np.full(P, s)
        W, sx, sy, sxy, _ = _stats(pp, R, t, sig, reach)
        a = stiffness * W / m
        J = objective(W, R, t, a, s)
        for _ in range(iterations):
            ok = W > 1e-12
            Wp, sxp, syp = W + a * m, sx + a[:, None] * s_sum, sy + a[:, None] * s_sum
            sxyp = sxy + a[:, None, None] * S
            xb, yb = sxp / np.maximum(Wp, 1e-30)[:, None], syp / np.maximum(Wp, 1e-30)[:, None]
            U, _, Vt = np.linalg.svd(sxyp - Wp[:, None, None] * xb[:, :, None] * yb[:, None, :])
            V = np.transpose(Vt, (0, 2, 1))
            D = np.tile(np.eye(3), (P, 1, 1))
            D[:, 2, 2] = np.where(np.linalg.det(V @ np.transpose(U, (0, 2, 1))) < 0, -1.0, 1.0)
            R1 = V @ D @ np.transpose(U, (0, 2, 1))
            t1 = yb - np.einsum("pij,pj->pi", R1, xb)
            dw, dt = log_so3(R1 @ np.transpose(R, (0, 2, 1))), t1 - t
            trials = [(np.stack([rotation(k * w) for w in dw]) @ R, t + k * dt) for k in accel]
            st = _stats(pp, np.stack([r for r, _ in trials]), np.stack([x for _, x in trials]), sig, reach)
            best, nR, nt, nst = np.where(ok, -np.inf, J), R.copy(), t.copy(), [W.copy(), sx.copy(), sy.copy(), sxy.copy()]
            for i, (Rk, tk) in enumerate(trials):
                Jk = objective(st[0][i], Rk, tk, a, s)
                better = ok & (Jk > best)
                best = np.where(better, Jk, best)
                nR[better], nt[better] = Rk[better], tk[better]
                for dst, src in zip(nst, st[:4]):
                    dst[better] = src[i][better]
            R, t, J, (W, sx, sy, sxy) = nR, nt, best, nst
    return R, t


def test_the_device_loop_follows_the_numpy_loop(device):
    rng = np.random.default_rng(7)
    src, tgt, truth = _pairs(rng, P=8, noise=0.01, outliers=20)
    pp = make_patch_pairs(src, tgt, device=device)
    sig = (0.2, 0.1, 0.05)
    R, t, _ = register_rigid(pp, sig, iterations=4, accel=(1.0, 3.0), stiffness=0.05)
    R_ref, t_ref = _numpy_register(pp, sig, 4, (1.0, 3.0), 0.05)
    np.testing.assert_allclose(R, R_ref, atol=1e-9)
    np.testing.assert_allclose(t, t_ref, atol=1e-9)
    tz = np.array([tr[1][2] for tr in truth])
    assert np.abs(t[:, 2] - tz).mean() < 0.5 * np.abs(tz).mean()     # and it registers (along the normal)


def test_transform_sets_sharing_a_grid_walk_get_their_own_walks_sums(device):
    # the over-relaxed trials are summed two sets to a walk of the patch grid; each set's moments must be the
    # floats of a walk of its own (an odd set count leaves the last one alone)
    from warpface.registration import _stats
    rng = np.random.default_rng(8)
    src, tgt, _ = _pairs(rng, P=4)
    pp = make_patch_pairs(src, tgt, device=device)
    R = np.stack([[rotation(rng.normal(size=3) * 0.2) for _ in range(4)] for _ in range(3)])
    t = rng.normal(size=(3, 4, 3)) * 0.1
    sigma = np.full(4, 0.06)
    together = _stats(pp, R, t, sigma, reach=3.0)
    for k in range(3):
        alone = _stats(pp, R[k], t[k], sigma, reach=3.0)
        for a, b in zip(together, alone):
            np.testing.assert_array_equal(a[k], b)
    assert together[0].min() > 0 and not np.array_equal(together[0][0], together[0][1])


def _texture(p):
    """A skin-like luminance pattern over points p (n, 3): a few waves 0.2-0.6 patch radii long."""
    return 0.5 + 0.05 * (np.cos(7.0 * p[:, 0] + 1.3 * p[:, 1]) + np.cos(11.0 * p[:, 1] - 2.0 * p[:, 0] + 0.5)
                         + np.cos(16.0 * (p[:, 0] + p[:, 1])))


def test_colour_holds_a_patch_where_its_texture_matches_on_a_plane(device):
    # a flat patch slid along its plane: the geometry cannot see the slide, the texture that moved with it can
    rng = np.random.default_rng(5)
    P, shift = 4, np.array([0.12, -0.08, 0.0])
    src, tgt, src_c, tgt_c = [], [], [], []
    for _ in range(P):
        u = rng.uniform(-0.5, 0.5, (400, 2))
        x = np.c_[u, np.zeros(len(u))][np.linalg.norm(u, axis=1) < 0.5]
        v = rng.uniform(-1.0, 1.0, (1600, 2))
        y = np.c_[v, rng.normal(scale=0.003, size=len(v))][np.linalg.norm(v, axis=1) < 1.0]
        src.append(x)
        tgt.append(y)
        src_c.append(_texture(x))
        # the target's skin is the source's moved by ``shift``, seen 20 % brighter, with sensor noise
        tgt_c.append(1.2 * _texture(y - shift) + rng.normal(scale=0.005, size=len(y)))
    sig = (0.2, 0.1, 0.05)
    _, t_geo, _ = register_rigid(make_patch_pairs(src, tgt, device=device), sig, iterations=6)
    pp = make_patch_pairs(src, tgt, device=device, source_colours=src_c, target_colours=tgt_c)
    _, t_col, _ = register_rigid(pp, sig, iterations=6, colour=3.0)
    err_geo = np.linalg.norm(t_geo - shift, axis=1)
    err_col = np.linalg.norm(t_col - shift, axis=1)
    assert err_geo.mean() > 0.05                    # position alone: nothing on a plane says where it slid
    assert err_col.max() < 0.02
    # the colour scale 0 is the position-only registration, the same floats
    _, t_off, _ = register_rigid(pp, sig, iterations=6, colour=0.0)
    np.testing.assert_array_equal(t_off, t_geo)


def test_a_plain_colour_changes_nothing(device):
    rng = np.random.default_rng(6)
    src, tgt, _ = _pairs(rng, P=3, noise=0.01)
    plain = [np.full(len(x), 0.4) for x in src], [np.full(len(y), 0.7) for y in tgt]
    _, t0, _ = register_rigid(make_patch_pairs(src, tgt, device=device), (0.2, 0.1), iterations=4)
    pp = make_patch_pairs(src, tgt, device=device, source_colours=plain[0], target_colours=plain[1])
    _, t1, _ = register_rigid(pp, (0.2, 0.1), iterations=4, colour=3.0)
    np.testing.assert_array_equal(t1, t0)
