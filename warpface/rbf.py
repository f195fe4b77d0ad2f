"""Key-point RBF deformation (paper section 4): host float64 fits, Warp dense evaluation.

Shapes: T frames, M key points, N points. Positions are float32 on the device, in stage units.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp
from threadpoolctl import threadpool_limits

from .device import run_split
from .errors import WarpfaceError
from .kernels import rbf as _k
from .settings import RBFSettings

__all__ = ["RBFModel", "fit_rbf", "compose_rigid", "deform", "PRODUCTS", "shared_centres", "frames_of", "deform_framed", "evaluate_numpy", "phi_numpy", "default_width"]

_KIND = {"gaussian": 0, "paper": 1, "thin_plate": 2, "linear": 3, "cubic": 4}


@dataclass
class RBFModel:
    """T per-frame RBF maps x -> [x +] affine_t(x) + sum_j phi(|x - c_tj|; eps s_tj) w_tj.

    centres (T, M, 3), coeffs (T, M, 3), affine (T, 4, 3) rows (b, a_x, a_y, a_z), all float64.
    Missing key points have zero coefficients. ``add_input`` is True in displacement mode.
    """

    centres: np.ndarray
    coeffs: np.ndarray
    affine: np.ndarray
    kernel: str
    eps: float
    add_input: bool
    scales: np.ndarray | None = None    # (T, M) per-centre multipliers of eps (local widths); None: all 1
    lip: np.ndarray | None = None       # (T, M) centres' lip coordinate (warpface.lips); None: all 0

    def scale_array(self) -> np.ndarray:
        """(T, M) float64 shape-parameter multipliers of every centre."""
        return np.ones(self.centres.shape[:2]) if self.scales is None else self.scales

    def lip_array(self) -> np.ndarray:
        """(T, M) float64 fourth coordinates of every centre."""
        return np.zeros(self.centres.shape[:2]) if self.lip is None else self.lip

    @property
    def frames(self) -> int:
        """T, the number of per-frame maps."""
        return self.centres.shape[0]


def phi_numpy(r: np.ndarray, kernel: str, eps: float) -> np.ndarray:
    """The kernel of ``kernel`` on distances r (any shape), float64."""
    if kernel == "gaussian":
        return np.exp(-((eps * r) ** 2))
    if kernel == "paper":
        return np.exp(-eps * r) * eps / np.sqrt(2 * np.pi)
    if kernel == "thin_plate":
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(r > 1e-20, r * r * np.log(np.maximum(r, 1e-300)), 0.0)
    if kernel == "linear":
        return -r
    if kernel == "cubic":
        return r**3
    raise ValueError(kernel)


def default_width(keypoints: np.ndarray, factor: float) -> float:
    """``factor`` times the median nearest-neighbour spacing of keypoints (M, 3), in their units."""
    k = keypoints[np.isfinite(keypoints).all(1)]
    if len(k) < 2:
        return 1.0
    d = np.linalg.norm(k[:, None] - k[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return float(factor * np.median(d.min(1)))


def local_scales(X: np.ndarray, width: float, factor: float, k: int = 3) -> np.ndarray:
    """(M,) multipliers of the shape parameter 1/width for centres X (M, 3): each centre's own width is ``factor``
    times its mean distance to its k nearest other centres, kept within [0.5, 1] x ``width``: dense key points
    (the lips) get a narrower reach, none a wider one (a wider reach on the sparse forehead carries motion too far).
    """
    M = len(X)
    if M <= k:
        return np.ones(M)
    d = _cdist4(X, X)
    np.fill_diagonal(d, np.inf)
    own = factor * np.sort(d, axis=1)[:, :k].mean(1)
    return width / np.clip(own, 0.5 * width, 1.0 * width)


def fit_rbf(src: np.ndarray, dst: np.ndarray, valid: np.ndarray, settings: RBFSettings, *, mm_per_unit: float,
            frame_labels=None, point_smoothing: np.ndarray | None = None, src_lip: np.ndarray | None = None,
            width_scale: np.ndarray | None = None, leave_one_out: bool = False):
    """Fit one map per frame taking src[t] onto dst[t].

    leave_one_out: also return (T, M, 3) leave-one-out residuals, NaN where not valid: for each key point the
    difference between its target and the map fitted to the others, from one solve (Rippa's closed form,
    e_k = c_k / (A^-1)_kk, exact for the smoothed and polynomial-augmented systems too). Returns (model, residuals)
    then.

    src: (M, 3) shared centres (the forward direction) or (T, M, 3) per-frame centres.
    src_lip: optional (M,) fourth coordinate of the shared centres (warpface.lips), shared by every frame.
    dst: (T, M, 3). valid: (T, M) bool, key points used in each frame's fit (others get zero weight).
    point_smoothing: optional (M,) extra smoothing per centre, added to settings.smoothing (exact where 0).
    width_scale: optional (M,) positive multipliers of each centre's kernel width (gaussian and paper kernels).
    Frames with equal masks and shared centres share one factorisation.
    """
    dst = np.asarray(dst, np.float64)
    T, M, _ = dst.shape
    shared = src.ndim == 2
    srcT = np.broadcast_to(np.asarray(src, np.float64), (T, M, 3)) if shared else np.asarray(src, np.float64)
    valid = np.asarray(valid, bool) & np.isfinite(dst).all(-1) & np.isfinite(srcT).all(-1)
    kernel, displacement = settings.kernel, settings.mode == "displacement"
    poly = displacement and settings.affine
    local = kernel in ("gaussian", "paper") and settings.width == "local" and not settings.width_mm
    if kernel in ("gaussian", "paper"):
        w = settings.width_mm / mm_per_unit if settings.width_mm else default_width(srcT[0][valid[0]], settings.width_factor)
        eps = 1.0 / max(w, 1e-12)
    else:
        eps = 1.0
    scales = np.ones((T, M))
    per_centre = local
    if width_scale is not None and kernel in ("gaussian", "paper"):
        ws = np.asarray(width_scale, np.float64).reshape(M)
        if not (np.isfinite(ws).all() and (ws > 0).all()):
            raise ValueError("fit_rbf: width_scale must be finite and positive")
        base = 1.0 / ws
        per_centre = per_centre or bool((ws != 1.0).any())
    else:
        base = np.ones(M)
    scales = scales * base[None, :]
    if src_lip is not None and not shared:
        raise ValueError("fit_rbf: src_lip needs shared centres")
    lip = None if src_lip is None else np.asarray(src_lip, np.float64).reshape(M)
    need = 4 if poly else 1
    centres = np.where(valid[..., None], srcT, 0.0)
    coeffs = np.zeros((T, M, 3))
    affine = np.zeros((T, 4, 3))
    loo = np.full((T, M, 3), np.nan) if leave_one_out else None
    cache: dict[bytes, tuple] = {}
    inverses: dict[bytes, np.ndarray] = {}
    with threadpool_limits(1):
        for t in range(T):
            idx = np.flatnonzero(valid[t])
            if len(idx) < need:
                label = frame_labels[t] if frame_labels is not None else t
                raise WarpfaceError(f"frame {label}: {len(idx)} usable key points, the RBF fit needs at least {need}")
            X = srcT[t, idx]
            Y = dst[t, idx] - X if displacement else dst[t, idx]
            if local:
                scales[t, idx] = local_scales(X, w, settings.width_factor) * base[idx]
            key = valid[t].tobytes() if shared else None
            if key is not None and key in cache:
                lu = cache[key]
            else:
                sm = settings.smoothing if point_smoothing is None else \
                    settings.smoothing + np.asarray(point_smoothing, np.float64)[idx]
                lu = _system(X, kernel, eps * scales[t, idx][None, :], sm, poly, None if lip is None else lip[idx])
                if key is not None:
                    cache[key] = lu
            A, shift, scale = lu
            rhs = np.zeros((A.shape[0], 3))
            rhs[: len(idx)] = Y
            try:
                sol = np.linalg.solve(A, rhs)
            except np.linalg.LinAlgError:
                sol = np.linalg.lstsq(A, rhs, rcond=None)[0]
            coeffs[t, idx] = sol[: len(idx)]
            if loo is not None:
                ikey = key if key is not None else (valid[t].tobytes(), t)
                if ikey not in inverses:
                    inverses[ikey] = np.diag(np.linalg.pinv(A))[: len(idx)]
                loo[t, idx] = sol[: len(idx)] / inverses[ikey][:, None]
            if poly:
                p = sol[len(idx):]   # (4, 3) on the shifted/scaled monomials [1, (x - shift)/scale]
                lin = p[1:] / scale[:, None]
                affine[t, 0] = p[0] - (shift / scale) @ p[1:]
                affine[t, 1:] = lin
    model = RBFModel(centres, coeffs, affine, kernel, eps, displacement, scales if per_centre else None,
                     None if lip is None else np.where(valid, lip[None, :], 0.0))
    return (model, loo) if leave_one_out else model


def _cdist4(a, b, la=None, lb=None):
    """Distances (A, B) between a (A, 3) and b (B, 3), with fourth coordinates la (A,), lb (B,) when given."""
    d2 = np.maximum(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1), 0.0)
    if la is not None or lb is not None:
        la = np.zeros(len(a)) if la is None else np.asarray(la, np.float64)
        lb = np.zeros(len(b)) if lb is None else np.asarray(lb, np.float64)
        d2 = d2 + (la[:, None] - lb[None, :]) ** 2
    return np.sqrt(d2)


def _system(X, kernel, eps, smoothing, displacement, lip=None):
    m = len(X)
    Phi = phi_numpy(_cdist4(X, X, lip, lip), kernel, eps) + np.diag(np.broadcast_to(np.asarray(smoothing, np.float64), (m,)))
    if not displacement:
        return Phi, None, None
    lo, hi = X.min(0), X.max(0)
    shift = (hi + lo) / 2
    scale = np.where(hi - lo > 0, (hi - lo) / 2, 1.0)
    P = np.concatenate([np.ones((m, 1)), (X - shift) / scale], axis=1)
    A = np.zeros((m + 4, m + 4))
    A[:m, :m] = Phi
    A[:m, m:] = P
    A[m:, :m] = P.T
    return A, shift, scale


def compose_rigid(model: RBFModel, R: np.ndarray, t: np.ndarray) -> RBFModel:
    """The maps x -> R_t f_t(x) + t_t for rigid motions R (T, 3, 3), t (T, 3) applied after ``model`` (displacement
    mode: f_t(x) = x + d_t(x)). Exact: the rotation distributes over the RBF weights and the affine part.
    """
    if not model.add_input:
        raise ValueError("compose_rigid needs a displacement-mode model")
    coeffs = np.einsum("tij,tmj->tmi", R, model.coeffs)
    aff = np.empty_like(model.affine)
    aff[:, 0] = np.einsum("tij,tj->ti", R, model.affine[:, 0]) + t
    # rows a_k of the linear part: L x = sum_k x_k a_k; new L' = R L + R - I
    L = np.transpose(model.affine[:, 1:], (0, 2, 1))              # (T, 3, 3) columns a_k
    L2 = np.einsum("tij,tjk->tik", R, L) + R - np.eye(3)
    aff[:, 1:] = np.transpose(L2, (0, 2, 1))
    return RBFModel(model.centres, coeffs, aff, model.kernel, model.eps, True, model.scales, model.lip)


def evaluate_numpy(model: RBFModel, points: np.ndarray, t: int, point_lip: np.ndarray | None = None) -> np.ndarray:
    """Host float64 reference of frame t's map on points (N, 3) -> (N, 3); point_lip (N,): their fourth
    coordinate when the model has lip coordinates on its centres (default 0).
    """
    x = np.asarray(points, np.float64)
    eps = model.eps * model.scale_array()[t][None, :]
    r = _cdist4(x, model.centres[t], point_lip, model.lip_array()[t])
    y = model.affine[t, 0] + x @ model.affine[t, 1:] + phi_numpy(r, model.kernel, eps) @ model.coeffs[t]
    return y + x if model.add_input else y


def _device_maps(model: RBFModel, device) -> _k.RBFMaps:
    """The model's maps on the device, float32: each centre one record (``_k.centre_record``), two uploads."""
    T, M = model.centres.shape[:2]
    rec = np.empty((T, M, 8), np.float32)
    rec[..., 0:3] = model.centres
    rec[..., 3] = model.lip_array()
    rec[..., 4:7] = model.coeffs
    # the shape parameter of each centre as the kernels took it: the float32 product of the two float32 factors
    rec[..., 7] = np.float32(model.eps) * model.scale_array().astype(np.float32)
    maps = _k.RBFMaps()
    maps.centres = wp.array(rec, dtype=_k.centre_record, device=device)
    maps.affine = wp.array(np.ascontiguousarray(model.affine, np.float32), dtype=wp.vec3, device=device)
    maps.kind, maps.add_input = _KIND[model.kernel], int(model.add_input)
    return maps


def _frame_range(maps: _k.RBFMaps, f0: int, f1: int) -> _k.RBFMaps:
    """The maps of frames f0..f1-1 (views, no copy)."""
    part = _k.RBFMaps()
    part.centres, part.affine = maps.centres[f0:f1], maps.affine[f0:f1]
    part.kind, part.add_input = maps.kind, maps.add_input
    return part


def _point_lip(point_lip, n: int, device) -> wp.array:
    if isinstance(point_lip, wp.array):
        return point_lip
    if point_lip is None:
        return wp.zeros(n, dtype=float, device=device)       # set on the device: no host array, no copy
    return wp.array(np.ascontiguousarray(point_lip, np.float32).reshape(n), dtype=float, device=device)


def frames_of(model: RBFModel, a: int, b: int) -> RBFModel:
    """The maps of frames a..b-1 only."""
    return RBFModel(model.centres[a:b], model.coeffs[a:b], model.affine[a:b], model.kernel, model.eps, model.add_input,
                    None if model.scales is None else model.scales[a:b], None if model.lip is None else model.lip[a:b])


def shared_centres(model: RBFModel):
    """(centres (M, 3), scales (M,), lip (M,)) float64 when every frame's map has the same centre, width and lip
    coordinate at each key point wherever its weight is not zero (the forward direction: the centres are the
    reference key points), else None. A zero weight adds nothing wherever its centre is.
    """
    T, M = model.centres.shape[:2]
    if T == 0 or M == 0:
        return None
    sc, lp = model.scale_array(), model.lip_array()
    if (model.centres == model.centres[:1]).all() and (sc == sc[:1]).all() and (lp == lp[:1]).all():
        return model.centres[0], sc[0], lp[0]          # the usual forward model: every frame the same centres
    used = (model.coeffs != 0).any(-1)                                   # (T, M)
    first = np.where(used.any(0), used.argmax(0), 0)
    j = np.arange(M)
    c, s, lip = model.centres[first, j], sc[first, j], lp[first, j]
    same = (model.centres == c[None]).all(-1) & (sc == s[None]) & (lp == lip[None])
    return (c, s, lip) if bool((same | ~used).all()) else None


def _shared_maps(model: RBFModel, rows, device) -> _k.SharedMaps:
    """The model's maps with shared centres (``shared_centres``) on the device, float32, weights in frame blocks."""
    c, s, lip = rows
    T, M = model.centres.shape[:2]
    B = -(-T // _k.FRAME_BLOCK)
    cols = np.zeros((M, B * _k.FRAME_BLOCK, 3), np.float32)
    cols[:, :T] = model.coeffs.transpose(1, 0, 2)
    maps = _k.SharedMaps()
    maps.centres = wp.array(np.ascontiguousarray(c, np.float32), dtype=wp.vec3, device=device)
    maps.scales = wp.array(np.ascontiguousarray(s, np.float32), dtype=float, device=device)
    maps.centre_lip = wp.array(np.ascontiguousarray(lip, np.float32), dtype=float, device=device)
    maps.coeffs = wp.array(cols, dtype=wp.vec3, device=device)
    maps.affine = wp.array(np.ascontiguousarray(model.affine, np.float32), dtype=wp.vec3, device=device)
    maps.frames, maps.kind, maps.eps, maps.add_input = T, _KIND[model.kernel], float(model.eps), int(model.add_input)
    return maps


# how deform evaluates maps that share their centres: "loop", each thread's loop over the centres for a few points
# (SHARED_BLOCK on a GPU, SHARED_BLOCK_CPU on a CPU), every kernel value weighting FRAME_BLOCK frames (the default);
# "matmul", the kernel values a tile at a time times the frames' weights as a block GEMM (wp.tile_matmul: cuBLASDx on
# CUDA, 1.1-1.6x as fast with 200 and 500 key points on an H100 and an H200, but each kernel kind and frame block
# compiles for 10-30 s on a machine's first use)
PRODUCTS = ("loop", "matmul")
_PRODUCT_FRAMES = (8, 16, 40)


def _product_maps(model: RBFModel, rows, frames: int, tile_centres: int, device):
    """The product kernel's centres4 (Mp,), eps (Mp,), weights (Mp, 3 B frames), affine (4, 3 B frames), float32."""
    c, s, lip = rows
    T, M = model.centres.shape[:2]
    B = -(-T // frames)
    Mp = max(1, -(-M // tile_centres)) * tile_centres
    c4 = np.zeros((Mp, 4), np.float32)
    c4[:M, :3], c4[:M, 3] = c, lip
    eps = np.zeros(Mp, np.float32)
    eps[:M] = model.eps * s
    w = np.zeros((Mp, B * frames, 3), np.float32)
    w[:M, :T] = model.coeffs.transpose(1, 0, 2)
    aff = model.affine.copy()
    if model.add_input:
        aff[:, 1:] += np.eye(3)                   # x + affine(x): the identity joins the linear rows
    a = np.zeros((4, B * frames, 3), np.float32)
    a[:, :T] = aff.transpose(1, 0, 2)
    arr = lambda v, dt: wp.array(np.ascontiguousarray(v), dtype=dt, device=device)  # noqa: E731
    return (arr(c4, wp.vec4), arr(eps, float), arr(w.reshape(Mp, -1), float), arr(a.reshape(4, -1), float)), B


def _deform_product(pts: wp.array, pl: wp.array, model: RBFModel, rows, out: wp.array, device, *, frames=None,
                    tile_points=_k.TILE_POINTS, tile_centres=_k.TILE_CENTRES, block_dim=_k.TILE_BLOCK_DIM,
                    tf32=False) -> None:
    """Fill out (T, N) vec3 with every frame's map of pts (N,), by the block GEMM of ``_k.shared_centres_product``.

    frames: frames a block (default: the first of 8, 16 and 40 that holds T, else 40; each block computes its
    points' kernel values once for that many frames, and one kernel is compiled for each of the three); the tile
    sizes, block_dim and tf32 as in the kernel module.
    """
    T, N = model.frames, pts.shape[0]
    frames = frames or next((f for f in _PRODUCT_FRAMES if T <= f), _PRODUCT_FRAMES[-1])
    (c4, eps, w, a), B = _product_maps(model, rows, frames, tile_centres, device)
    points4 = wp.empty((N, 1), dtype=wp.vec4, device=device)
    aug = wp.empty((N, 4), dtype=float, device=device)
    wp.launch(_k.pack_points, dim=N, inputs=[pts, pl], outputs=[points4, aug], device=device)
    # the (T, N) vec3 output seen as (T, N, 3) floats: the kernel stores a frame's three columns at once
    flat = wp.array(ptr=out.ptr, dtype=float, shape=(T, N, 3), device=out.device)
    kernel = _k.shared_centres_product(_KIND[model.kernel], frames, tile_points, tile_centres, tf32)
    wp.launch_tiled(kernel, dim=(-(-N // tile_points), B), inputs=[points4, aug, c4, eps, w, a],
                    outputs=[flat], block_dim=block_dim, device=device)


def deform(points, model: RBFModel, *, device: str, out=None, point_lip=None, product: str = "loop") -> wp.array:
    """Deform one point set (N, 3) by every frame's map. Returns a Warp array (T, N) of vec3 on ``device``.

    point_lip: (N,) fourth coordinates of the points (warpface.lips) for a model with lip coordinates on its centres; None: 0.
    Maps that share their centres (the forward direction) evaluate each kernel value once for many frames, by
    ``product`` (one of ``PRODUCTS``); other maps, one kernel value per point, centre and frame.
    """
    if product not in PRODUCTS:
        raise ValueError(f"product must be one of {PRODUCTS}, got {product!r}")
    pts = points if isinstance(points, wp.array) else wp.array(np.ascontiguousarray(points, np.float32), dtype=wp.vec3, device=device)
    T, N = model.frames, pts.shape[0]
    pl = _point_lip(point_lip, N, device)
    if out is None:
        out = wp.empty((T, N), dtype=wp.vec3, device=device)
    # a block of FRAME_BLOCK frames costs about as much as one frame of the general kernel: worth it from half a block
    rows = shared_centres(model) if 2 * T >= _k.FRAME_BLOCK and N > 0 else None
    if rows is not None and product == "matmul" and out.is_contiguous:
        _deform_product(pts, pl, model, rows, out, device)
        return out
    if rows is not None:
        shared = _shared_maps(model, rows, device)
        B = -(-T // _k.FRAME_BLOCK)
        # without lip coordinates on either side the kernel leaves the fourth coordinate out
        lips = point_lip is not None or model.lip is not None
        per_thread = _k.SHARED_BLOCK if wp.get_device(device).is_cuda else _k.SHARED_BLOCK_CPU
        kernel = _k.shared_blocks(_KIND[model.kernel], per_thread, lips=lips)

        def block(a, b):
            wp.launch(kernel, dim=(B, -(-(b - a) // per_thread)), inputs=[pts, pl, int(a), int(b), shared],
                      outputs=[out], device=device)

        run_split(device, N, block, module=kernel.module)
        return out
    maps = _device_maps(model, device)

    def chunk(f0, f1):
        wp.launch(_k.deform_shared_points, dim=(f1 - f0, N), inputs=[pts, pl, _frame_range(maps, f0, f1)],
                  outputs=[out[f0:f1]], device=device)

    run_split(device, T, chunk, min_chunk=1, module=_k)
    return out


def deform_framed(points, point_frame, model: RBFModel, *, device: str, point_lip=None, out=None) -> wp.array:
    """Deform P points, each by the map of its frame. points (P, 3), point_frame (P,) int32, point_lip (P,) or
    None; out: a (P,) vec3 array to write into (default: a new one). Returns (P,) vec3. Fastest with the points
    grouped by frame. On CUDA the kernel takes the approximate square root and exp (``framed_blocks``).
    """
    pts = points if isinstance(points, wp.array) else wp.array(np.ascontiguousarray(points, np.float32), dtype=wp.vec3, device=device)
    pf = point_frame if isinstance(point_frame, wp.array) else wp.array(np.ascontiguousarray(point_frame, np.int32), dtype=wp.int32, device=device)
    if out is None:
        out = wp.empty(pts.shape[0], dtype=wp.vec3, device=device)
    # points given frame by frame (the usual order) share each centre's loads, FRAMED_BLOCK at a time; without lip
    # coordinates on either side the kernel leaves the fourth coordinate out
    lips = point_lip is not None or model.lip is not None
    pl = _point_lip(point_lip, pts.shape[0], device) if lips else wp.empty(0, dtype=float, device=device)
    wp.launch(_k.framed_blocks(_KIND[model.kernel], lips=lips), dim=-(-pts.shape[0] // _k.FRAMED_BLOCK),
              inputs=[pts, pf, pl, _device_maps(model, device)], outputs=[out], device=device)
    return out
