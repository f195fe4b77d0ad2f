"""Dense RBF deformation: Warp (CPU, CUDA) against scipy's RBFInterpolator, N points x M centres x T frames.

    python benchmarks/bench_rbf.py [--n 150000] [--frames 40] [--centres 68 200 500]

Both directions: forward D(F^0 -> F^t) (shared centres, one launch for all frames) and inverse D(F^t -> F^0)
(new centres every frame). scipy is timed on one frame and scaled by T. Checks Warp against scipy first. The
forward is timed both ways deform evaluates shared centres: each thread's loop over the centres for two points
(four on a CPU; ``loop``, the default; its kernel alone also with one, four and eight points a thread, and four
with CUDA's fast math) and the block GEMM (``product="matmul"``); the inverse's kernel alone with four points of a frame a thread
(the default, here without lip coordinates and with CUDA's fast math), the same with the correctly rounded square
root, four with the lip coordinate (zeros), eight and one; and the inverse's map packing and upload alone.
``--sweep`` times the block GEMM's frames a block, tile sizes and block size on each GPU.
"""
import argparse
import os
import sys
import time

import numpy as np
from scipy.interpolate import RBFInterpolator

sys.path.insert(0, os.path.dirname(__file__))
from _common import devices, face_like, print_measurement, timeit  # noqa: E402
from floors import describe, rates  # noqa: E402
from warpface.kernels import rbf as _kr  # noqa: E402

import warpface.rbf as _rbf  # noqa: E402
from warpface.rbf import deform, deform_framed, fit_rbf  # noqa: E402
from warpface.settings import RBFSettings  # noqa: E402


def parser():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=150_000)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--centres", type=int, nargs="+", default=[68, 200, 500])
    ap.add_argument("--cpu-frames", type=int, default=4, help="frames timed on the CPU backend (scaled to --frames)")
    ap.add_argument("--devices", nargs="+", default=None, help="default: the CPU and every GPU")
    ap.add_argument("--sweep", action="store_true", help="also time the block GEMM's shapes (GPUs only)")
    return ap


def measure(a):
    """(title, rows, columns) of this benchmark for parsed arguments ``a``."""
    rng = np.random.default_rng(0)
    X = face_like(a.n, rng)
    rows = []
    s = RBFSettings(kernel="linear", affine=True, smoothing=0.0)
    for M in a.centres:
        K0 = X[rng.choice(a.n, M, replace=False)].astype(np.float64)
        Kt = K0[None] + rng.normal(scale=0.2, size=(a.frames, M, 3))
        fit_rbf(K0, Kt, np.ones((a.frames, M), bool), s, mm_per_unit=10.0)          # compile and warm up
        t0 = time.perf_counter()
        sp = RBFInterpolator(K0, Kt[0] - K0, kernel="linear", degree=1)
        ref = X + sp(X)
        t_scipy = (time.perf_counter() - t0) * a.frames
        for dev in (getattr(a, "devices", None) or devices()):
            T = a.frames if dev != "cpu" else min(a.cpu_frames, a.frames)
            sub = fit_rbf(K0, Kt[:T], np.ones((T, M), bool), s, mm_per_unit=10.0)
            got = deform(X, sub, device=dev).numpy()[0]
            rel = float(np.abs(got - ref).max() / np.abs(ref).max())
            import warp as wp
            Xd = wp.array(X, dtype=wp.vec3, device=dev)
            out = wp.empty((T, a.n), dtype=wp.vec3, device=dev)
            rep = 3 if dev == "cpu" else 10
            t_fwd = timeit(lambda: deform(Xd, sub, device=dev, out=out), dev, repeat=rep) * a.frames / T
            # the forward kernel alone with 1, 2 (the default on a GPU), 4 (on a CPU) and 8 points a thread, and 4 with CUDA's fast math
            shared = _rbf._shared_maps(sub, _rbf.shared_centres(sub), dev)
            B, none = -(-T // _kr.FRAME_BLOCK), wp.empty(0, dtype=float, device=dev)
            fwd = {}
            for name, blk, fast in (("1", 1, False), ("2", 2, False), ("4", 4, False), ("8", 8, False), ("4fast", 4, True)):
                k = _kr.shared_blocks(3, blk, lips=False, fast_math=fast)
                fwd[name] = timeit(lambda k=k, blk=blk: wp.launch(k, dim=(B, -(-a.n // blk)), inputs=[Xd, none, 0, a.n, shared],
                                                                  outputs=[out], device=dev), dev, repeat=rep) * a.frames / T
            # the block GEMM, opt-in (on the CPU only for the smallest size: it is no faster there)
            t_mm = (timeit(lambda: deform(Xd, sub, device=dev, out=out, product="matmul"), dev, repeat=rep) * a.frames / T
                    if dev != "cpu" or M <= 68 else float("nan"))
            inv = fit_rbf(Kt[:T], np.broadcast_to(K0, (T, M, 3)), np.ones((T, M), bool), s, mm_per_unit=10.0)
            pf = wp.array(np.repeat(np.arange(T, dtype=np.int32), a.n), dtype=wp.int32, device=dev)
            Pd = wp.array(np.tile(X, (T, 1)), dtype=wp.vec3, device=dev)
            res = wp.empty_like(Pd)
            t_inv = timeit(lambda: deform_framed(Pd, pf, inv, device=dev, out=res), dev, repeat=rep) * a.frames / T
            t_maps = timeit(lambda: _rbf._device_maps(inv, dev), dev, repeat=rep)
            # the inverse's kernels alone, the maps already on the device: FRAMED_BLOCK points of a frame a thread (the
            # default), eight, and one point a thread (the reference)
            maps, zero = _rbf._device_maps(inv, dev), wp.zeros(T * a.n, dtype=float, device=dev)
            none = wp.empty(0, dtype=float, device=dev)
            kern = {}
            for name, k, dim, lip in (("blocks", _kr.framed_blocks(3, lips=False), -(-T * a.n // _kr.FRAMED_BLOCK), none),
                                      ("blocks_lip", _kr.framed_blocks(3), -(-T * a.n // _kr.FRAMED_BLOCK), zero),
                                      ("blocks8", _kr.framed_blocks(3, 8, lips=False), -(-T * a.n // 8), none),
                                      ("blocks_ieee", _kr.framed_blocks(3, lips=False, fast_math=False),
                                       -(-T * a.n // _kr.FRAMED_BLOCK), none),
                                      ("points", _kr.deform_framed_points, T * a.n, zero)):
                kern[name] = timeit(lambda k=k, dim=dim, lip=lip: wp.launch(k, dim=dim, inputs=[Pd, pf, lip, maps],
                                                                            outputs=[res], device=dev),
                                    dev, repeat=rep) * a.frames / T
            pairs = a.n * M * a.frames
            # forward: the kernel matrix once (N x M values), then a product with T frames' coefficients (N x M x T
            # 3-vector multiply-adds), T frames of points written; inverse: N x M x T kernel values, each with its
            # multiply-add, T frames of points read and written. A linear kernel value costs a distance evaluation
            r = rates(dev)
            f_fwd = r.seconds(dists=a.n * M, madds=pairs, nbytes=12 * a.n * (a.frames + 1))
            f_inv = r.seconds(dists=pairs, madds=pairs, nbytes=24 * a.n * a.frames)
            rows.append(dict(M=M, device=dev, fwd_ms=f"{t_fwd * 1e3:.2f}", fwd_floor_ms=f"{f_fwd * 1e3:.3g}",
                             fwd_x_floor=f"{t_fwd / f_fwd:.1f}",
                             **{f"fwd_kernel_{k}pt_ms": f"{v * 1e3:.2f}" for k, v in fwd.items()},
                             fwd_matmul_ms=f"{t_mm * 1e3:.2f}",
                             matmul_x_floor=f"{t_mm / f_fwd:.1f}", inv_ms=f"{t_inv * 1e3:.2f}",
                             inv_kernel_ms=f"{kern['blocks'] * 1e3:.2f}",
                             inv_kernel_ieee_ms=f"{kern['blocks_ieee'] * 1e3:.2f}", inv_maps_ms=f"{t_maps * 1e3:.2f}", inv_kernel_lip_ms=f"{kern['blocks_lip'] * 1e3:.2f}", inv_kernel_8pt_ms=f"{kern['blocks8'] * 1e3:.2f}", inv_kernel_1pt_ms=f"{kern['points'] * 1e3:.2f}",
                             inv_floor_ms=f"{f_inv * 1e3:.3g}", inv_x_floor=f"{t_inv / f_inv:.1f}",
                             scipy_ms=f"{t_scipy * 1e3:.0f}", speedup_vs_scipy=f"{t_scipy / t_fwd:.0f}x",
                             max_rel_err=f"{rel:.1e}", rates=describe(r)))
    return (f"RBF deformation, N={a.n}, T={a.frames} (linear kernel + affine; scipy timed on 1 frame x T); floors: "
            "forward N x M kernel values + N x M x T multiply-adds, inverse N x M x T of both", rows,
            ["M", "device", "fwd_ms", "fwd_floor_ms", "fwd_x_floor", "fwd_kernel_1pt_ms", "fwd_kernel_2pt_ms",
             "fwd_kernel_4pt_ms", "fwd_kernel_8pt_ms", "fwd_kernel_4fastpt_ms", "fwd_matmul_ms", "matmul_x_floor", "inv_ms",
             "inv_kernel_ms", "inv_kernel_ieee_ms", "inv_maps_ms", "inv_kernel_lip_ms", "inv_kernel_8pt_ms", "inv_kernel_1pt_ms", "inv_floor_ms", "inv_x_floor",
             "scipy_ms", "speedup_vs_scipy", "max_rel_err", "rates"])


def _gemm_alone(cols: int, tp: int, tm: int, tf32: bool):
    """The block GEMM of the forward product with its kernel values read from memory: its multiply-adds alone."""
    import warp as wp

    @wp.kernel(name=f"bench_gemm_alone_{cols}_{tp}_{tm}_{int(tf32)}", module="unique", enable_backward=False)
    def gemm(phi: wp.array2d(dtype=float), weights: wp.array2d(dtype=float), out: wp.array2d(dtype=float)):
        i = wp.tid()
        acc = wp.tile_zeros(shape=(tp, cols), dtype=float)
        for m in range(phi.shape[1] // tm):
            p = wp.tile_load(phi, shape=(tp, tm), offset=(i * tp, m * tm))
            w = wp.tile_load(weights, shape=(tm, cols), offset=(m * tm, 0))
            if wp.static(tf32):
                wp.tile_matmul(p, w, acc, precision="tf32")
            else:
                wp.tile_matmul(p, w, acc)
        wp.tile_store(out, acc, offset=(i * tp, 0))

    return gemm


def sweep(a):
    """(title, rows, columns): the block GEMM's forward time over its shapes, the largest --centres, each GPU; and
    the GEMM alone (kernel values read from memory), float32 and TF32.
    """
    import warp as wp

    import warpface.rbf as rbf
    rng = np.random.default_rng(0)
    X = face_like(a.n, rng)
    M = max(a.centres)
    K0 = X[rng.choice(a.n, M, replace=False)].astype(np.float64)
    Kt = K0[None] + rng.normal(scale=0.2, size=(a.frames, M, 3))
    model = fit_rbf(K0, Kt, np.ones((a.frames, M), bool), RBFSettings(kernel="linear", affine=True, smoothing=0.0),
                    mm_per_unit=10.0)
    rows_of = rbf.shared_centres(model)
    ref = np.stack([rbf.evaluate_numpy(model, X[:4096], t) for t in (0, a.frames - 1)])
    scale = np.abs(ref).max()
    # (frames a block, points a tile, centres a tile, threads a block, TF32)
    shapes = [(40, 64, 32, 128, False), (40, 64, 64, 128, False), (40, 128, 32, 256, False), (16, 64, 32, 128, False),
              (40, 64, 32, 128, True)]
    rows = []
    for dev in a.devices or [d for d in devices() if d != "cpu"]:
        Xd = wp.array(X, dtype=wp.vec3, device=dev)
        pl = wp.zeros(a.n, dtype=float, device=dev)
        out = wp.empty((a.frames, a.n), dtype=wp.vec3, device=dev)
        for frames, tp, tm, bd, tf32 in shapes:
            def run():
                rbf._deform_product(Xd, pl, model, rows_of, out, dev, frames=frames, tile_points=tp, tile_centres=tm,
                                    block_dim=bd, tf32=tf32)
            row = dict(device=dev, what="product", frames=frames, tile=f"{tp} x {tm}", block=bd,
                       precision="tf32" if tf32 else "float32")
            c0 = time.perf_counter()
            try:
                run()
                wp.synchronize_device(dev)
                compile_s = time.perf_counter() - c0
                t = timeit(run, dev, repeat=5)
            except Exception as e:  # a shape cuBLASDx or shared memory cannot take
                rows.append(dict(row, ms=f"failed: {str(e)[:60]}"))
                continue
            got = out.numpy()[[0, a.frames - 1], :4096]
            rows.append(dict(row, ms=f"{t * 1e3:.3f}", first_call_s=f"{compile_s:.1f}",
                             max_rel_err=f"{np.abs(got - ref).max() / scale:.1e}"))
        # the GEMM alone, its operands in memory: the multiply-adds' own time at these tile shapes
        Mp, cols = -(-M // 32) * 32, 3 * a.frames
        phi = wp.array(rng.uniform(-1, 1, (a.n, Mp)).astype(np.float32), dtype=float, device=dev)
        w = wp.array(rng.uniform(-1, 1, (Mp, cols)).astype(np.float32), dtype=float, device=dev)
        prod = wp.empty((a.n, cols), dtype=float, device=dev)
        for tf32 in (False, True):
            g = _gemm_alone(cols, 64, 32, tf32)
            def run():
                wp.launch_tiled(g, dim=-(-a.n // 64), inputs=[phi, w], outputs=[prod], block_dim=128, device=dev)
            c0 = time.perf_counter()
            run()
            wp.synchronize_device(dev)
            compile_s = time.perf_counter() - c0
            t = timeit(run, dev, repeat=5)
            sub = phi.numpy()[:2048].astype(np.float64) @ w.numpy().astype(np.float64)
            err = np.abs(prod.numpy()[:2048] - sub).max() / np.abs(sub).max()
            rows.append(dict(device=dev, what=f"GEMM alone {a.n} x {Mp} x {cols}", frames=a.frames, tile="64 x 32",
                             block=128, precision="tf32" if tf32 else "float32", ms=f"{t * 1e3:.3f}",
                             first_call_s=f"{compile_s:.1f}", max_rel_err=f"{err:.1e}",
                             rate=f"{a.n * Mp * cols / t / 1e12:.1f} T multiply-adds/s"))
    return (f"RBF forward as a block GEMM, N={a.n}, M={M}, T={a.frames}, linear kernel: frames a block, tile "
            "(points x centres), threads a block; the first call includes compiling", rows,
            ["device", "what", "frames", "tile", "block", "precision", "ms", "first_call_s", "max_rel_err", "rate"])


if __name__ == "__main__":
    print_measurement(measure, parser)
    if parser().parse_args().sweep:
        print_measurement(sweep, parser)
