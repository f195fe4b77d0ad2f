import numpy as np
import pytest
from scipy.interpolate import RBFInterpolator

from warpface.rbf import compose_rigid, deform, deform_framed, evaluate_numpy, fit_rbf
from warpface.settings import RBFSettings

SCIPY_KERNEL = {"linear": "linear", "thin_plate": "thin_plate_spline", "cubic": "cubic", "gaussian": "gaussian"}


def _data(rng, M=40, N=3000, T=3):
    K0 = rng.uniform(-5, 5, (M, 3))
    Kt = K0[None] + rng.normal(scale=0.3, size=(T, M, 3)) + np.array([0.5, -0.2, 0.1])
    X = rng.uniform(-6, 6, (N, 3))
    return K0, Kt, X


@pytest.mark.parametrize("kernel", ["linear", "thin_plate", "cubic", "gaussian"])
@pytest.mark.parametrize("smoothing", [0.0, 0.3])
def test_displacement_mode_matches_scipy(device, kernel, smoothing):
    rng = np.random.default_rng(1)
    K0, Kt, X = _data(rng)
    s = RBFSettings(kernel=kernel, mode="displacement", affine=True, smoothing=smoothing, width_mm=40.0)
    model = fit_rbf(K0, Kt, np.ones(Kt.shape[:2], bool), s, mm_per_unit=10.0)
    got = deform(X, model, device=device).numpy()
    for t in range(Kt.shape[0]):
        ref = X + RBFInterpolator(K0, Kt[t] - K0, kernel=SCIPY_KERNEL[kernel], degree=1, smoothing=smoothing,
                                  epsilon=model.eps)(X)
        rel = np.abs(got[t] - ref).max() / np.abs(ref).max()
        assert rel <= 1e-4, (kernel, smoothing, t, rel)


def test_paper_mode_gaussian_matches_scipy_without_polynomial(device):
    rng = np.random.default_rng(2)
    K0, Kt, X = _data(rng, M=30)
    s = RBFSettings(kernel="gaussian", mode="paper", smoothing=0.0, width_mm=30.0)
    model = fit_rbf(K0, Kt, np.ones(Kt.shape[:2], bool), s, mm_per_unit=10.0)
    got = deform(X, model, device=device).numpy()
    ref = RBFInterpolator(K0, Kt[0], kernel="gaussian", degree=-1, epsilon=model.eps)(X)
    assert np.abs(got[0] - ref).max() / np.abs(ref).max() <= 1e-4
    # the paper's weakness: far from every key point, absolute-position RBFs collapse towards the origin
    far = np.array([[60.0, 60.0, 60.0]])
    assert np.linalg.norm(deform(far, model, device=device).numpy()[0, 0]) < 1.0


def test_paper_kernel_interpolates_key_points_exactly(device):
    rng = np.random.default_rng(3)
    K0, Kt, _ = _data(rng, M=25)
    model = fit_rbf(K0, Kt, np.ones(Kt.shape[:2], bool), RBFSettings(kernel="paper", mode="paper", smoothing=0.0),
                    mm_per_unit=10.0)
    got = deform(K0, model, device=device).numpy()
    assert np.abs(got - Kt).max() < 2e-3


def test_missing_key_points_are_left_out_of_that_frame(device):
    rng = np.random.default_rng(4)
    K0, Kt, X = _data(rng, M=30, T=2)
    valid = np.ones((2, 30), bool)
    valid[1, :5] = False
    Kt_bad = Kt.copy()
    Kt_bad[1, :5] = np.nan
    s = RBFSettings(kernel="linear", affine=True, smoothing=0.0)
    model = fit_rbf(K0, Kt_bad, valid, s, mm_per_unit=10.0)
    ref = X + RBFInterpolator(K0[5:], Kt[1, 5:] - K0[5:], kernel="linear", degree=1)(X)
    got = deform(X, model, device=device).numpy()[1]
    assert np.isfinite(got).all()
    assert np.abs(got - ref).max() / np.abs(ref).max() <= 1e-4


def test_inverse_direction_with_per_frame_centres(device):
    rng = np.random.default_rng(5)
    K0, Kt, _ = _data(rng, M=30, T=3)
    s = RBFSettings(kernel="thin_plate", affine=True, smoothing=0.0)
    inv = fit_rbf(Kt, np.broadcast_to(K0, Kt.shape), np.ones(Kt.shape[:2], bool), s, mm_per_unit=10.0)
    pts = [rng.uniform(-5, 5, (n, 3)) for n in (100, 250, 70)]
    frame = np.concatenate([np.full(len(p), t, np.int32) for t, p in enumerate(pts)])
    got = deform_framed(np.concatenate(pts), frame, inv, device=device).numpy()
    ref = np.concatenate([p + RBFInterpolator(Kt[t], K0 - Kt[t], kernel="thin_plate_spline", degree=1)(p)
                          for t, p in enumerate(pts)])
    assert np.abs(got - ref).max() / np.abs(ref).max() <= 1e-4
    # key points of every frame map back onto the reference key points
    back = deform_framed(Kt.reshape(-1, 3), np.repeat(np.arange(3, dtype=np.int32), 30), inv, device=device).numpy()
    assert np.abs(back - np.tile(K0, (3, 1))).max() < 1e-3


@pytest.mark.parametrize("kernel", ["gaussian", "linear"])
def test_framed_points_in_any_order_give_each_frames_map_bit_for_bit(device, kernel):
    # runs of one frame that do not start or end on a block of four, then points in random frame order: each point
    # gets exactly the floats of its own frame's map evaluated alone (on CUDA, within the approximate square root
    # and exp of the framed kernels' fast math)
    from warpface.rbf import frames_of
    rng = np.random.default_rng(8)
    K0, Kt, _ = _data(rng, M=45, T=3)
    s = RBFSettings(kernel=kernel, affine=True, smoothing=0.0, width_mm=30.0)
    inv = fit_rbf(Kt, np.broadcast_to(K0, Kt.shape), np.ones(Kt.shape[:2], bool), s, mm_per_unit=10.0,
                  width_scale=rng.uniform(0.6, 1.4, 45) if kernel == "gaussian" else None)
    frame = np.concatenate([np.full(n, t, np.int32) for t, n in enumerate((101, 250, 70))]
                           + [rng.integers(0, 3, 63).astype(np.int32)])
    X = rng.uniform(-5, 5, (len(frame), 3))
    got = deform_framed(X, frame, inv, device=device).numpy()
    import warp as wp
    for t in range(3):
        alone = deform(X[frame == t], frames_of(inv, t, t + 1), device=device).numpy()[0]
        if wp.get_device(device).is_cuda:
            np.testing.assert_allclose(got[frame == t], alone, rtol=0, atol=2e-6 * np.abs(alone).max())
        else:
            np.testing.assert_array_equal(got[frame == t], alone)
    ref = np.concatenate([evaluate_numpy(inv, X[frame == t], t) for t in range(3)])
    assert np.abs(np.concatenate([got[frame == t] for t in range(3)]) - ref).max() <= 1e-4 * np.abs(ref).max()
    # the same floats with eight points a thread
    from warpface.kernels import rbf as k

    import warpface.rbf as rbf
    pts, pf = wp.array(X, dtype=wp.vec3, device=device), wp.array(frame, dtype=wp.int32, device=device)
    eight = wp.empty_like(pts)
    wp.launch(k.framed_blocks(rbf._KIND[kernel], 8), dim=-(-len(X) // 8),
              inputs=[pts, pf, wp.zeros(len(X), dtype=float, device=device), rbf._device_maps(inv, device)],
              outputs=[eight], device=device)
    np.testing.assert_array_equal(eight.numpy(), got)
    # deform_framed left the lip coordinate out (the model has none): the kernel with it, on zeros, agrees
    four = wp.empty_like(pts)
    wp.launch(k.framed_blocks(rbf._KIND[kernel], 4, lips=True), dim=-(-len(X) // 4),
              inputs=[pts, pf, wp.zeros(len(X), dtype=float, device=device), rbf._device_maps(inv, device)],
              outputs=[four], device=device)
    np.testing.assert_array_equal(four.numpy(), got)


def test_compose_rigid_is_exact(device):
    rng = np.random.default_rng(6)
    K0, Kt, X = _data(rng, M=20, T=2)
    model = fit_rbf(K0, Kt, np.ones(Kt.shape[:2], bool), RBFSettings(kernel="gaussian", affine=False, width_mm=40),
                    mm_per_unit=10.0)
    th = 0.3
    R = np.stack([np.eye(3), [[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]]])
    t = np.array([[0, 0, 0], [1.0, 2.0, -0.5]])
    comp = compose_rigid(model, R, t)
    got = deform(X, comp, device=device).numpy()
    for f in range(2):
        ref = evaluate_numpy(model, X, f) @ R[f].T + t[f]
        assert np.abs(got[f] - ref).max() < 1e-3


def test_settings_reject_unknown_kernel():
    with pytest.raises(ValueError, match="kernel"):
        RBFSettings(kernel="spline")


def test_local_widths_interpolate_and_match_a_float64_reference(device):
    # a tight cluster of key points beside sparse ones: 'local' gives the cluster narrower kernels, interpolates
    # every key point exactly, and the Warp evaluation matches the float64 host reference with the same widths
    rng = np.random.default_rng(5)
    K0 = np.concatenate([rng.uniform(-1, 1, (8, 3)), rng.uniform(-5, 5, (25, 3))])
    Kt = K0[None] + rng.normal(scale=0.2, size=(2, 33, 3))
    s = RBFSettings(kernel="gaussian", smoothing=0.0, width="local")
    model = fit_rbf(K0, Kt, np.ones((2, 33), bool), s, mm_per_unit=10.0)
    sc = model.scale_array()
    assert sc[:, :8].mean() > 1.3 * sc[:, 8:].mean()                 # the cluster's widths are the narrower
    assert sc.max() <= 2.0 + 1e-9 and sc.min() >= 1.0 - 1e-9   # within [0.5, 1] x the global width
    got = deform(K0, model, device=device).numpy()
    assert np.abs(got - Kt).max() < 2e-4
    X = rng.uniform(-6, 6, (2000, 3))
    ref = evaluate_numpy(model, X, 1)
    assert np.abs(deform(X, model, device=device).numpy()[1] - ref).max() / np.abs(ref).max() < 1e-4
    glob = fit_rbf(K0, Kt, np.ones((2, 33), bool), RBFSettings(kernel="gaussian", smoothing=0.0), mm_per_unit=10.0)
    assert glob.scales is None and not np.allclose(evaluate_numpy(glob, X, 1), ref)
    with pytest.raises(ValueError):
        RBFSettings(width="adaptive")


def test_a_wider_centre_carries_its_motion_further_and_matches_the_host_reference(device):
    # two key points 1 unit apart, one of them moving: doubling the moving one's width carries more of its motion
    # to a point 3 units beyond it, while both key points stay interpolated
    K0 = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 5, 0], [5.0, 5, 0]])
    Kt = K0.copy()[None]
    Kt[0, 0] += [0.0, 0.0, 1.0]
    s = RBFSettings(kernel="gaussian", smoothing=0.0, width_mm=20.0)
    valid = np.ones((1, 4), bool)
    plain = fit_rbf(K0, Kt, valid, s, mm_per_unit=10.0)
    wide = fit_rbf(K0, Kt, valid, s, mm_per_unit=10.0, width_scale=np.array([2.0, 1.0, 1.0, 1.0]))
    X = np.array([[-3.0, 0, 0]])
    assert evaluate_numpy(wide, X, 0)[0, 2] > 2.0 * evaluate_numpy(plain, X, 0)[0, 2] > 0
    assert np.abs(deform(K0, wide, device=device).numpy()[0] - Kt[0]).max() < 1e-4
    Y = np.random.default_rng(1).uniform(-4, 6, (500, 3))
    ref = evaluate_numpy(wide, Y, 0)
    assert np.abs(deform(Y, wide, device=device).numpy()[0] - ref).max() < 1e-4
    assert fit_rbf(K0, Kt, valid, s, mm_per_unit=10.0, width_scale=np.ones(4)).scales is None
    with pytest.raises(ValueError):
        fit_rbf(K0, Kt, valid, s, mm_per_unit=10.0, width_scale=np.array([1.0, 0.0, 1.0, 1.0]))
    for bad in (dict(contour_width=0.0), dict(brow_width=float("nan")), dict(width_factor=-1.0), dict(width_mm=0.0)):
        with pytest.raises(ValueError):
            RBFSettings(**bad)


@pytest.mark.parametrize("kernel, affine, smoothing", [("gaussian", False, 0.1), ("thin_plate", True, 0.0),
                                                      ("linear", True, 0.01)])
def test_leave_one_out_residuals_match_refitting_without_each_point(kernel, affine, smoothing):
    rng = np.random.default_rng(3)
    K0 = rng.uniform(-5, 5, (20, 3))
    Kt = K0[None] + rng.normal(scale=0.3, size=(2, 20, 3))
    s = RBFSettings(kernel=kernel, affine=affine, smoothing=smoothing, width_mm=40.0, select="fixed")
    valid = np.ones((2, 20), bool)
    _, loo = fit_rbf(K0, Kt, valid, s, mm_per_unit=10.0, leave_one_out=True)
    for t in range(2):
        for k in (0, 7, 19):
            v = valid.copy()
            v[:, k] = False
            m = fit_rbf(K0, Kt, v, s, mm_per_unit=10.0)
            # the map fitted to the others, at the left-out point: its target minus that is the residual
            pred = evaluate_numpy(m, K0[k:k + 1], t)[0] - K0[k]
            np.testing.assert_allclose(loo[t, k], (Kt[t, k] - K0[k]) - pred, atol=1e-6)


@pytest.mark.parametrize("kernel", ["gaussian", "thin_plate", "linear"])
def test_shared_centres_give_the_general_kernels_result_bit_for_bit(device, kernel, monkeypatch):
    import warpface.rbf as rbf
    rng = np.random.default_rng(5)
    K0, Kt, X = _data(rng, M=30, N=2000, T=11)                    # 11 frames: one full block of 8, one partial
    valid = rng.random(Kt.shape[:2]) > 0.15                        # key points missing in some frames
    s = RBFSettings(kernel=kernel, mode="displacement", affine=True, width_mm=25.0)
    model = fit_rbf(K0, Kt, valid, s, mm_per_unit=10.0, src_lip=rng.normal(size=30),
                    width_scale=rng.uniform(0.5, 1.5, 30) if kernel == "gaussian" else None)
    assert rbf.shared_centres(model) is not None
    lip = rng.normal(size=len(X))
    shared = deform(X, model, device=device, point_lip=lip, product="loop").numpy()
    monkeypatch.setattr(rbf, "shared_centres", lambda m: None)     # the per-frame kernel
    general = deform(X, model, device=device, point_lip=lip, product="loop").numpy()
    np.testing.assert_array_equal(shared, general)
    ref = evaluate_numpy(model, X, 7, point_lip=lip)
    assert np.abs(shared[7] - ref).max() <= 1e-4 * np.abs(ref).max()


@pytest.mark.parametrize("kernel, T", [("gaussian", 11), ("thin_plate", 20), ("linear", 4), ("cubic", 17)])
def test_the_block_product_matches_the_float64_reference(device, kernel, T):
    # the forward maps as a block GEMM: partial point tiles (2050 = 32 x 64 + 2), partial centre tiles (70 key
    # points), partial frame blocks, missing key points, lip coordinates and per-centre widths all reach it
    rng = np.random.default_rng(7)
    K0, Kt, X = _data(rng, M=70, N=2050, T=T)
    valid = rng.random(Kt.shape[:2]) > 0.15
    s = RBFSettings(kernel=kernel, mode="displacement", affine=True, width_mm=25.0)
    model = fit_rbf(K0, Kt, valid, s, mm_per_unit=10.0, src_lip=rng.normal(size=70),
                    width_scale=rng.uniform(0.5, 1.5, 70) if kernel == "gaussian" else None)
    lip = rng.normal(size=len(X))
    got = deform(X, model, device=device, point_lip=lip, product="matmul").numpy()
    loop = deform(X, model, device=device, point_lip=lip, product="loop").numpy()
    for t in (0, T // 2, T - 1):
        ref = evaluate_numpy(model, X, t, point_lip=lip)
        scale = np.abs(ref).max()
        # no less accurate than the loop, both float32
        assert np.abs(got[t] - ref).max() <= max(2 * np.abs(loop[t] - ref).max(), 1e-5 * scale), (kernel, t)
    with pytest.raises(ValueError, match="product"):
        deform(X, model, device=device, product="gemm")


def test_moving_centres_are_not_shared():
    import warpface.rbf as rbf
    rng = np.random.default_rng(6)
    K0, Kt, _ = _data(rng, T=4)
    inverse = fit_rbf(Kt, np.broadcast_to(K0, Kt.shape), np.ones(Kt.shape[:2], bool),
                      RBFSettings(kernel="linear", mode="displacement", affine=True), mm_per_unit=10.0)
    assert rbf.shared_centres(inverse) is None
