"""Motion transfer (paper section 6): a tracked performance onto another face.

Shapes: T frames; the source has N tracked points S (T, N, 3) and landmark key points; the target has V points
T0 (V, 3) and L landmarks. Lengths in stage units.

Methods:
  'displacement' (default): a dense map from each target point to a point of the source's reference face (a
      landmark thin-plate map, the nearest source point facing the same way, refined by a stiff-to-soft
      non-rigid ICP), and each frame's source displacement copied across (optionally in the source head's frame
      and through the map's local Jacobian); from a point-cloud source onto a mesh, smoothed over the mesh.
  'paper': sections 6.1-6.4 as written: deform every source frame into the target's space with the landmark
      RBF (eq. 6), sample key points on the target, pair them with the nearest deformed source points, and
      move the target's key points along eq. 7's directions with eq. 8's weights (eq. 9).
"""
from __future__ import annotations

import numpy as np

from .errors import WarpfaceError
from .geometry import ring_average, surface_spacing, vertex_normals
from .nearest import PointIndex
from .rbf import deform, deform_framed, evaluate_numpy, fit_rbf
from .rigid import kabsch
from .scene import TrackedScene
from .settings import RBFSettings, TransferSettings

__all__ = ["TransferSettings", "transfer_motion"]


def _landmark_pairs(src_kp, src_ids, src_origin, tgt_lm, tgt_ids, what):
    lm = np.array([o == "landmark" for o in src_origin])
    sid = {int(i): k for k, i in enumerate(src_ids) if lm[k]}
    pairs = [(sid[int(i)], j) for j, i in enumerate(tgt_ids) if int(i) in sid]
    if len(pairs) < 4:
        raise WarpfaceError(f"{what}: {len(pairs)} target landmark ids match the source's landmark key points, "
                            f"expected at least 4")
    a, b = np.array(pairs).T
    return a, b


def _head_motion(S: np.ndarray, ref: int):
    """Rigid motion of each frame of tracked points S (T, N, 3) relative to frame ref, robustly reweighted."""
    T = S.shape[0]
    R = np.tile(np.eye(3), (T, 1, 1))
    t = np.zeros((T, 3))
    x0 = S[ref].astype(np.float64)
    for f in range(T):
        w = np.ones(len(x0))
        for _ in range(5):   # expression moves much of the face: fit the most rigid 30 % (trimmed Kabsch)
            R[f], t[f] = kabsch(x0, S[f].astype(np.float64), w)
            r = np.linalg.norm(x0 @ R[f].T + t[f] - S[f], axis=1)
            w = (r <= np.quantile(r, 0.3)).astype(np.float64)
    return R, t


def _oriented_normals(points: np.ndarray, triangles: np.ndarray | None, *, device: str,
                      motion: np.ndarray | None = None) -> np.ndarray:
    """Unit normals (N, 3) float64 of points (N, 3): area-weighted vertex normals when triangles (F, 3) are given,
    else neighbourhood-PCA normals oriented consistently over the surface, away from the centre overall
    (PointIndex.oriented_normals; motion (T, N, 3), the same points in every frame, keeps touching lips apart).
    """
    P = np.asarray(points, np.float64)
    if triangles is not None and len(triangles):
        return vertex_normals(P[None], np.asarray(triangles, np.int64), device=device)[0].astype(np.float64)
    index = PointIndex(P.astype(np.float32), device=device)
    return index.oriented_normals(P - P.mean(0), motion=motion).astype(np.float64)


def _mapped_normals(Q, nQ, m, dev, h):
    """Normals (V, 3) of the target points Q (V, 3) with normals nQ after the map m: two tangent vectors carried
    by the map (finite differences of step h), crossed.
    """
    a = np.where(np.abs(nQ[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t1 = np.cross(nQ, a)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-12)
    t2 = np.cross(nQ, t1)
    y = deform(np.concatenate([Q, Q + h * t1, Q + h * t2]), m, device=dev).numpy()[0].astype(np.float64)
    y0, y1, y2 = np.split(y, 3)
    n = np.cross(y1 - y0, y2 - y0)
    return y0, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _surface_correspondence(P: np.ndarray, nP: np.ndarray, Q: np.ndarray, nQ: np.ndarray, Kp: np.ndarray,
                           Kq: np.ndarray, settings: TransferSettings, *, device: str, facing_cos: float,
                           report=None) -> np.ndarray:
    """Index (V,) int64 of the source point of P (N, 3) (unit normals nP) that matches each target point of
    Q (V, 3) (normals nQ), given matching landmarks Kp, Kq (L, 3).

    A thin-plate map Q -> P through the landmarks, then each mapped point's nearest source point among those facing
    the same way (their normals' cosine at least facing_cos); then ``refine`` rounds of non-rigid ICP: the map is
    refitted through the landmarks (exact), ``refine_points`` random target points pulled to their matches and
    ``refine_reverse`` random source points pulling the mapped target point nearest them (smoothed, stiff to soft),
    so the surface shape, not only the landmarks, places the cheeks and the jaw. Works at a face scale of ~38 units.
    """
    s = settings
    k = 38.0 / max(float(np.linalg.norm(np.ptp(Q, axis=0))), 1e-12)
    P, Q, Kp, Kq = P * k, Q * k, Kp * k, Kq * k
    idx = PointIndex(P.astype(np.float32), device=device)
    tps = RBFSettings(kernel="thin_plate", affine=True, smoothing=0.0)
    rng = np.random.default_rng(s.seed)
    h = 0.5 * surface_spacing(Q) + 1e-6
    src, dst, smooth = Kq, Kp, np.zeros(len(Kq))
    from .progress import Reporter
    with (report or Reporter(True)).bar(s.refine + 1, "matching the faces") as bar:
        for it in range(s.refine + 1):
            m = fit_rbf(src, dst[None], np.ones((1, len(src)), bool), tps, mm_per_unit=10.0, point_smoothing=smooth)
            mapped, n_m = _mapped_normals(Q, nQ, m, device, h)
            _, j = idx.nearest(mapped.astype(np.float32), facing=(n_m, nP, facing_cos))
            nn = j.numpy().astype(np.int64)
            miss = nn < 0
            if miss.any():     # nothing faces that way anywhere: fall back to the plain nearest point
                nn[miss] = idx.nearest(mapped[miss].astype(np.float32))[1].numpy()
            bar.update()
            if it == s.refine:
                break
            # fresh steering points every round (no round's sampling biases the map), and a stiff-to-soft schedule:
            # the first rounds fix the faces' overall proportions, the last ones local shape
            sub = np.sort(rng.choice(len(Q), size=min(s.refine_points, len(Q)), replace=False))
            src = np.concatenate([Kq, Q[sub]])
            dst = np.concatenate([Kp, P[nn[sub]]])
            lam = s.refine_smoothing * s.refine_anneal ** (s.refine - 1 - it)
            smooth = np.concatenate([np.zeros(len(Kq)), np.full(len(sub), lam)])
            if s.refine_reverse:
                # the reverse direction too: random source points pull the mapped target point nearest them
                # (facing the same way), so the map cannot leave parts of the source unmatched, squeezing others
                ps = rng.choice(len(P), size=min(s.refine_reverse, len(P)), replace=False)
                _, jj = PointIndex(mapped.astype(np.float32), device=device).nearest(
                    P[ps].astype(np.float32), facing=(nP[ps], n_m, facing_cos))
                jj = jj.numpy().astype(np.int64)
                ps, jj = ps[jj >= 0], jj[jj >= 0]
                jj, first = np.unique(jj, return_index=True)        # one constraint per centre
                ps = ps[first]
                keep = ~np.isin(jj, sub)
                jj, ps = jj[keep], ps[keep]
                src = np.concatenate([src, Q[jj]])
                dst = np.concatenate([dst, P[ps]])
                smooth = np.concatenate([smooth, np.full(len(jj), lam)])
    return nn


def transfer_motion(source: TrackedScene, target_points: np.ndarray, target_landmarks: np.ndarray,
                    target_ids: np.ndarray, settings: TransferSettings | None = None, *,
                    target_triangles: np.ndarray | None = None, what: str = "target", report=None) -> np.ndarray:
    """Transferred target points (T, V, 3) float32 for every source frame.

    source: a tracked result (points (T, N, 3), its key points, times, reference, topology or None, head motion
    or None). target_points (V, 3); target_landmarks (L, 3) with target_ids (L,); target_triangles (F, 3) when the
    target is a mesh (its normals steer the 'surface' correspondence). report: a
    :class:`warpface.progress.Reporter` for a progress bar.
    """
    from .device import resolve_device
    s = settings or TransferSettings()
    dev = resolve_device(s.device)
    S = np.asarray(source.points, np.float64)
    T = S.shape[0]
    ref = source.reference
    sk = source.keypoints
    a, b = _landmark_pairs(sk.positions[ref], sk.ids, sk.origin, target_landmarks, target_ids, what)
    Ks = np.asarray(sk.positions, np.float64)[:, a]        # (T, L', 3)
    Kt = np.asarray(target_landmarks, np.float64)[b]
    T0 = np.asarray(target_points, np.float64)
    rbf = RBFSettings(kernel="linear", affine=True, smoothing=0.01)
    if s.method == "paper":
        return _paper(S, Ks, Kt, T0, rbf, s, dev, ref)
    # dense correspondence: each target point -> the source reference, through a landmark thin-plate map
    # refined by snapping to the nearest source point; with correspondence='tracked', the source reference is
    # first tracked onto the target face with the section 5 machinery (a two-frame capture), and each target
    # point takes the source point that landed nearest to it
    m = None
    if s.correspondence == "landmarks" or s.scale:
        m = fit_rbf(Kt, Ks[ref][None], np.ones((1, len(b)), bool), RBFSettings(kernel="thin_plate", affine=True,
                    smoothing=0.0), mm_per_unit=10.0)
    if not s.remove_head_motion:
        R, t = np.tile(np.eye(3), (T, 1, 1)), np.zeros((T, 3))
    elif source.head is not None:
        R, t = source.head.rotation, source.head.translation    # the tracker's own estimate (whole-scan ICP)
    else:
        R, t = _head_motion(S, ref)
    local = (S - t[:, None]) @ R                             # R^T (S - t): expression only, in the head's frame
    if s.correspondence == "surface":
        nP = _oriented_normals(S[ref], source.triangles(), device=dev, motion=local)
        nQ = _oriented_normals(T0, target_triangles, device=dev)
        cos = s.facing_cos if source.triangles() is not None else s.facing_cos_points
        i0 = _surface_correspondence(S[ref], nP, T0, nQ, Ks[ref], Kt, s, device=dev, facing_cos=cos, report=report)
    elif s.correspondence == "tracked":
        from .template import fit_to_scan
        S_on_T = fit_to_scan(S[ref], Ks[ref], T0, Kt, device=dev, seed=s.seed, head_motion=True)
        _, i0 = PointIndex(S_on_T.astype(np.float32), device=dev).nearest(T0.astype(np.float32))
    else:
        T_in_S = deform(T0, m, device=dev).numpy()[0]
        _, i0 = PointIndex(S[ref].astype(np.float32), device=dev).nearest(T_in_S)
    nn = (i0 if isinstance(i0, np.ndarray) else i0.numpy())[:, None]
    J = None
    if s.scale:
        # local Jacobian of the target->source map, inverted: source displacements scaled to the target's proportions
        h = 0.05 * surface_spacing(T0) + 1e-4
        Jt = np.empty((len(T0), 3, 3))
        for c in range(3):
            e = np.zeros(3)
            e[c] = h
            Jt[:, :, c] = (evaluate_numpy(m, T0 + e, 0) - evaluate_numpy(m, T0 - e, 0)) / (2 * h)
        J = np.linalg.inv(Jt)
    # from a point cloud, each copied displacement is that of one sample near the matched skin, so the copies
    # carry the source's sampling as noise (a mesh source's vertices are the skin itself): half-steps towards the
    # 1-ring mean on the target mesh low-pass it (lips and lids part along the mesh's open seams, so no step
    # averages across them)
    smooth = s.displacement_smoothing if source.triangles() is None else 0
    if target_triangles is None or len(target_triangles) == 0:
        smooth = 0
    ring = ring_average(target_triangles, len(T0)) if smooth else None
    out = np.empty((T, len(T0), 3), np.float32)
    for f in range(T):
        disp = (local[f] - S[ref])[nn].mean(1)
        if J is not None:
            disp = np.einsum("nij,nj->ni", J, disp)
        for _ in range(smooth):
            disp = 0.5 * (disp + ring @ disp)
        y = T0 + s.alpha * disp
        if s.head_motion:
            # the target turns about its own centre as the source head turned, and travels as the source's centre did
            cT, cS = T0.mean(0), S[ref].mean(0)
            y = (y - cT) @ R[f].T + cT + (R[f] @ cS + t[f] - cS)
        out[f] = y
    return out


def _paper(S, Ks, Kt, T0, rbf, s, dev, ref=0):
    """Sections 6.1-6.4."""
    T = S.shape[0]
    rng = np.random.default_rng(s.seed)
    sel = np.sort(rng.choice(len(T0), size=min(s.keypoints, len(T0)), replace=False))
    Kt_i = T0[sel]                                                  # 6.2 (1)
    # eq. 6: D^t(F^t -> T^0), a per-frame map with the source landmarks of that frame as centres
    m = fit_rbf(Ks, np.broadcast_to(Kt, Ks.shape).copy(), np.ones(Ks.shape[:2], bool), rbf, mm_per_unit=10.0)
    frame = np.repeat(np.arange(T, dtype=np.int32), S.shape[1])
    FT = deform_framed(S.reshape(-1, 3), frame, m, device=dev).numpy().reshape(S.shape)
    idx = PointIndex([FT[f] for f in range(T)], device=dev)
    q = np.tile(Kt_i, (T, 1))
    _, nn = idx.nearest(q, np.repeat(np.arange(T, dtype=np.int32), len(sel)))
    Kf = idx.points_np[nn.numpy()].reshape(T, len(sel), 3).astype(np.float64)   # 6.2 (2)
    # eq. 8 uses |Kf^0 - Kf^t| (how far the source moved, seen in the target's space); alpha scales it
    W = s.alpha * np.linalg.norm(Kf[ref][None] - Kf, axis=2)          # (T, K)
    V = Kf - Kt_i[None]
    nrm = np.linalg.norm(V, axis=2, keepdims=True)
    V = np.where(nrm > 1e-12, V / np.maximum(nrm, 1e-12), 0.0)        # eq. 7
    # eq. 7's direction points from the target towards the deformed source; its change over time is the motion
    disp = W[..., None] * np.sign(np.einsum("tkd,tkd->tk", V, Kf - Kf[ref][None]))[..., None] * V
    dst = Kt_i[None] + disp                                         # eq. 9 key-point targets
    m2 = fit_rbf(Kt_i, dst, np.ones(dst.shape[:2], bool), RBFSettings(kernel="linear", affine=True, smoothing=0.01),
                 mm_per_unit=10.0)
    return deform(T0, m2, device=dev).numpy().astype(np.float32)
