"""Tracking: the reference frame's points follow the face through every frame (paper sections 4 and 5)."""
from __future__ import annotations

import time

import numpy as np
import warp as wp

from .capture import Capture, TrackResult
from .device import resolve_device
from .errors import WarpfaceError
from .insertion import inlier_mask, refine_candidates, select_candidates
from .kernels import geometry as _geo
from .kernels import nearest as _nk
from .keypoints import KeyPointSet
from .lips import LipSplit
from .nearest import FrameIndex, PointIndex, surface_spacing
from .progress import Reporter
from .rbf import compose_rigid, deform, evaluate_numpy, fit_rbf, frames_of
from .rigid import SHARED_AFTER, head_motion
from .settings import TrackSettings

__all__ = ["track", "vertex_normals"]


class _Tracker:
    def __init__(self, capture: Capture, settings: TrackSettings, device: str, report: Reporter):
        self.cap, self.s, self.device, self.report = capture, settings, device, report
        self.T = capture.frames
        self.ref = capture.reference
        self.F0 = np.asarray(capture.scans[capture.reference], np.float32)
        self.N = len(self.F0)
        self.mmu = capture.mm_per_unit
        with report.bar(2, "indexing scans") as bar:
            # frames_per_chunk streams long captures: only one chunk of frames is on the device at a time
            self.scan_index = FrameIndex(capture.scans, device=device, frames_per_chunk=settings.frames_per_chunk)
            bar.update()
            self.ref_index = PointIndex(self.F0, device=device)
            bar.update()
        self.F0_wp = wp.array(self.F0, dtype=wp.vec3, device=device)
        self.others = np.array([t for t in range(self.T) if t != self.ref])
        self.use_head = settings.head_motion and settings.rbf.mode == "displacement"
        self.plane_error = settings.insertion.error_metric == "plane"
        self.head_R = np.tile(np.eye(3), (self.T, 1, 1))
        self.head_t = np.zeros((self.T, 3))
        self._group_cache: dict = {}
        self.lips: LipSplit | None = None
        self.F0_lift = None

    def set_lip_split(self, kp: KeyPointSet):
        """Let the lips part (RBFSettings.lip_split_mm), from the reference frame's inner-lip landmarks."""
        r = self.s.rbf
        if r.lip_split_mm <= 0 or r.mode != "displacement":
            return
        self.lips = LipSplit.from_keypoints(kp.ref, kp.ids, lift=r.lip_split_mm / self.mmu, reach=r.lip_reach_mm / self.mmu)
        if self.lips is None:
            self.report.info("lip split off: it needs the iBUG landmark ids 8, 27 and 60-67 at the reference frame")
        else:
            self.F0_lift = wp.array(self.lips.lifted(self.F0).astype(np.float32), dtype=float, device=self.device)

    def lift(self, points: np.ndarray, normals: np.ndarray | None = None, labels: np.ndarray | None = None):
        """(n,) fourth coordinates of reference-frame points (n, 3) with optional normals (n, 3) and lip labels
        (n,) (LipSplit.side), or None without a lip split."""
        return None if self.lips is None else self.lips.lifted(points, normals, labels)

    def _groups(self, frames: int, n: int) -> wp.array:
        """The frame (0..frames-1 within a chunk) of each of frames x n flattened queries, made once per shape."""
        key = (frames, n)
        if key not in self._group_cache:
            self._group_cache[key] = wp.array(np.repeat(np.arange(frames, dtype=np.int32), n), dtype=wp.int32,
                                              device=self.device)
        return self._group_cache[key]

    def estimate_head_motion(self, kp: KeyPointSet):
        if self.use_head:
            reach = self.s.head_motion_reach_mm / self.mmu
            if reach > 0 and not kp.has_contour():
                # without the jaw contour the open jaw is 'far from every landmark' too: the weights would fit it
                # (detected jaw-brow 1.88 -> 2.21 mm)
                self.report.info("head motion: equal sample weights (weighting by the distance to the landmarks "
                                 "needs the jaw-contour landmarks, iBUG 0-16)")
                reach = 0.0
            with self.report.bar(1, "head motion") as bar:
                self.head_R, self.head_t = head_motion(self.scan_index, self.F0, self.ref,
                                                       kp.frames, kp.valid, seed=self.s.insertion.seed,
                                                       keypoint_reach=reach,
                                                       shared_after=SHARED_AFTER if self.s.head_motion_shared else None)
                bar.update()

    def _point_smoothing(self, kp: KeyPointSet) -> np.ndarray | None:
        """(M,) extra RBF smoothing per key point: RBFSettings.landmark_smoothing at the landmarks."""
        lam = self.s.rbf.landmark_smoothing
        return lam * kp.is_landmark().astype(np.float64) if lam > 0 else None

    def _width_scale(self, kp: KeyPointSet) -> np.ndarray | None:
        """(M,) kernel-width multipliers at the jaw-contour and brow landmarks (RBFSettings.contour_width, brow_width);
        displacement mode only (the paper's variant has one width)."""
        r = self.s.rbf
        return kp.width_scale(r.contour_width, r.brow_width) if r.mode == "displacement" else None

    def evaluate(self, kp: KeyPointSet):
        """Fit, deform and measure: (deformed (T, N, 3) numpy, nearest distance (T, N), metric error (T, N))."""
        if self.use_head:
            local = np.einsum("tji,tmj->tmi", self.head_R, kp.frames - self.head_t[:, None])   # R^T (K - t)
            model = fit_rbf(kp.ref, local, kp.valid, self.s.rbf, mm_per_unit=self.mmu, frame_labels=self.cap.times,
                            src_lift=self.lift(kp.ref), point_smoothing=self._point_smoothing(kp),
                            width_scale=self._width_scale(kp))
            model = compose_rigid(model, self.head_R, self.head_t)
        else:
            model = fit_rbf(kp.ref, kp.frames, kp.valid, self.s.rbf, mm_per_unit=self.mmu, frame_labels=self.cap.times,
                            src_lift=self.lift(kp.ref), point_smoothing=self._point_smoothing(kp),
                            width_scale=self._width_scale(kp))
        P = np.empty((self.T, self.N, 3), np.float32)
        d = np.empty((self.T, self.N), np.float32)
        e = d if not self.plane_error else np.empty((self.T, self.N), np.float32)
        for a, b in self.scan_index.ranges():
            idx_c = self.scan_index.index(a)
            Pc = deform(self.F0_wp, frames_of(model, a, b), device=self.device, point_lift=self.F0_lift)
            flat = Pc.flatten()
            dist, idx = idx_c.nearest(flat, self._groups(b - a, self.N))
            d[a:b] = dist.numpy().reshape(b - a, self.N)
            if self.plane_error:
                e[a:b] = idx_c.point_to_plane(flat, idx, self.scan_index.chunk_normals(a)).numpy().reshape(b - a, self.N)
            P[a:b] = Pc.numpy()
        return model, P, d, e

    def project(self, P: np.ndarray, reference: np.ndarray | None = None):
        """Snap tracked points (T, n, 3) onto the scan's tangent planes; returns them and the new nearest distance.

        reference: the points' reference-frame positions (n, 3), kept exactly (default: the reference scan)."""
        n = P.shape[1]
        Pn = np.empty_like(P, dtype=np.float32)
        d = np.empty((self.T, n), np.float32)
        for a, b in self.scan_index.ranges():
            idx_c = self.scan_index.index(a)
            groups = self._groups(b - a, n)
            flat = wp.array(np.ascontiguousarray(P[a:b].reshape(-1, 3), np.float32), dtype=wp.vec3, device=self.device)
            _, idx = idx_c.nearest(flat, groups)
            out = wp.empty_like(flat)
            wp.launch(_nk.project_to_plane, dim=flat.shape[0],
                      inputs=[flat, idx, idx_c.points, self.scan_index.chunk_normals(a), float(2.0 / self.mmu)],
                      outputs=[out], device=self.device)
            Pn[a:b] = out.numpy().reshape(b - a, n, 3)
            dd, _ = idx_c.nearest(out, groups)
            d[a:b] = dd.numpy().reshape(b - a, n)
        Pn[self.ref] = self.F0 if reference is None else reference
        d[self.ref] = 0.0
        return Pn, d

    def distance(self, P: np.ndarray) -> np.ndarray:
        """(T, n) distance from points (T, n, 3) to the nearest scan point of their frame."""
        T, n, _ = P.shape
        return self.scan_index.nearest(P.reshape(-1, 3), np.repeat(np.arange(T), n))[0].reshape(T, n)

    def stats(self, e: np.ndarray) -> tuple[float, float]:
        x = e[self.others].astype(np.float64) * self.mmu
        return float(x.mean()), float(np.sqrt((x * x).mean()))

    def keypoint_error(self, kp: KeyPointSet) -> np.ndarray:
        """(M,) mean distance from each key point's frame positions to that frame's scan, over valid frames."""
        pos = np.where(np.isfinite(kp.frames), kp.frames, 0.0)
        d = self.distance(pos)
        v = kp.valid.copy()
        v[self.ref] = False
        return np.where(v, d, 0.0).sum(0) / np.maximum(v.sum(0), 1)


def track(capture: Capture, settings: TrackSettings | None = None, *, quiet: bool = True,
          carry: np.ndarray | None = None, carry_normals: np.ndarray | None = None,
          carry_lips: np.ndarray | None = None) -> TrackResult:
    """Track ``capture``: deform its reference frame onto every frame with key-point RBFs, inserting key points
    where the error is high (paper section 5) until it stops improving.

    carry: other points (V, 3) on the reference frame's surface (a fitted template) that follow the same final
    deformation and surface projection; they come back as ``result.carried`` (T, V, 3) and ``carried_error``.
    carry_normals: their unit normals (V, 3), which pick each one's lip where the lips touch (warpface.lips).
    carry_lips: (V,) the lip each belongs to along its mesh (warpface.lips.lip_labels: +1 upper, -1 lower, 0
    unknown), which decides before the normals do.

    Returns a :class:`TrackResult` with points (T, N, 3) and error (T, N) in stage units."""
    s = settings or TrackSettings()
    report = Reporter(quiet)
    device = resolve_device(s.device)
    if capture.keypoints is None:
        if not capture.views:
            raise WarpfaceError(f"{capture.path}: the capture has no key points and no cameras with images")
        from .landmarks import detect_keypoints
        detect_keypoints(capture, device=device, report=report)
    t_start = time.perf_counter()
    tr = _Tracker(capture, s, device, report)
    ins = s.insertion
    radius = ins.radius_mm / tr.mmu
    rng = np.random.default_rng(ins.seed)
    kp = KeyPointSet.from_landmarks(capture.keypoints, capture.keypoint_ids, capture.reference)
    if kp.count == 0:
        raise WarpfaceError(f"{capture.path}: no usable key points at the reference frame")
    deg = 2 if s.keypoint_filter == "quadratic" else 0
    # the head motion first (from the raw landmarks and the whole scans), then the landmarks' low-pass runs in the
    # head's frame, so a turning head does not lag behind (public-smile: 1.22 -> 0.79 mm true error)
    tr.set_lip_split(kp)
    tr.estimate_head_motion(kp)
    head = (tr.head_R, tr.head_t) if tr.use_head else (None, None)
    ksig = s.keypoint_smoothing_frames
    if ksig == "auto":
        # fast motion wants a narrow filter, slow motion and noisy detections a wide one: let the landmarks say,
        # each its own where neighbours > 0 (the motion differs across the face: jaw-brow's nose bridge stays still)
        local, nb = kp.in_head(*head), s.keypoint_smoothing_neighbours
        pick = local.choose_sigmas(capture.times, deg, neighbours=nb) if nb > 0 else local.choose_sigma(capture.times, deg)
        ksig = 1.5 if pick is None else pick
        msg = f"sigma {ksig:g} frames" if np.ndim(ksig) == 0 else \
            f"sigma {np.median(ksig):g} frames (per landmark {ksig.min():g}-{ksig.max():g})"
        report.info(f"key-point low-pass: {msg}, chosen by cross-validation")
    kp = kp.smoothed_in_head(*head, ksig, capture.times, capture.reference, degree=deg)
    landmarks = kp

    model, P, dist, err = tr.evaluate(kp)
    mean, rmse = tr.stats(err)
    iterations = [dict(iteration=0, mean_mm=round(mean, 4), rmse_mm=round(rmse, 4), keypoints=kp.count, added=0,
                       removed=0, seconds=round(time.perf_counter() - t_start, 3), lip_split=tr.lips is not None,
                       smoothing_frames=float(np.median(ksig)))]
    report.info(f"iteration 0: {kp.count} key points, mean {mean:.3f} mm, rmse {rmse:.3f} mm")
    eligible = inlier_mask(tr.ref_index, surface_spacing(tr.F0)) if ins.iterations else None
    with report.bar(ins.iterations, "inserting key points") as bar:
        for it in range(1, ins.iterations + 1):
            t0 = time.perf_counter()
            # points already near a key point cannot become one again
            near_kp = np.zeros(tr.N, bool)
            if kp.count:
                _, kidx = tr.ref_index.nearest(kp.ref)
                near_kp[kidx.numpy()] = True
            picked, info = select_candidates(tr.ref_index, err, eligible & ~near_kp, tr.ref, ins, radius, rng)
            t_cand = time.perf_counter()
            if len(picked) == 0:
                report.info(f"iteration {it}: no candidates left; stopping")
                break
            pos, valid = refine_candidates(picked, tr.ref_index, tr.scan_index, P, tr.ref, ins, radius)
            t_ref = time.perf_counter()
            # a key point the registration could place in fewer than half of the frames carries no motion
            placed = valid[tr.others].mean(0) >= 0.5 if len(tr.others) else np.ones(len(picked), bool)
            picked, pos, valid = picked[placed], pos[:, placed], valid[:, placed]
            if len(picked) == 0:
                report.info(f"iteration {it}: no candidate could be registered; stopping")
                break
            new = kp.extend(tr.F0[picked].astype(np.float64), pos, valid)
            is_added = np.arange(new.count) >= kp.count
            asig = s.added_smoothing_frames
            if asig is None:
                asig = ksig
                if s.keypoint_smoothing_frames == "auto":
                    # noisier registrations (sparse scans) get a wider low-pass than the landmarks', never a
                    # narrower one: cross-validation undersmooths errors correlated over time, as registration lag is
                    own = new.in_head(*head).choose_sigma(capture.times, deg, columns=is_added)
                    if np.ndim(ksig):
                        # with per-landmark widths, the floor is the width of the key point's nearest landmark
                        near = ((new.ref[:, None] - landmarks.ref[None]) ** 2).sum(-1).argmin(1)
                        asig = np.where(is_added, np.maximum(ksig[near], own or 0.0), 0.0)
                    else:
                        asig = max(ksig, own) if own is not None else ksig
            new = new.smoothed_in_head(*head, asig, capture.times, capture.reference, columns=is_added, degree=deg)
            removed = 0
            if ins.prune:
                ke = tr.keypoint_error(new)
                is_new = np.arange(new.count) >= kp.count
                thresh = ke[is_new].max() if is_new.any() else np.inf
                drop = (~is_new) & (ke > thresh)
                if ins.keep_landmarks:
                    drop &= ~new.is_landmark()
                # never prune a frame below a solvable fit
                if (new.valid[:, ~drop].sum(1) >= 8).all():
                    removed = int(drop.sum())
                    new = new.subset(~drop)
            t_eval = time.perf_counter()
            model_n, P_n, dist_n, err_n = tr.evaluate(new)
            mean_n, rmse_n = tr.stats(err_n)
            t_end = time.perf_counter()
            # where the iteration's time went (evaluate: RBF fit, deformation both ways, nearest-point error)
            info["stage_seconds"] = dict(candidates=round(t_cand - t0, 3), refine=round(t_ref - t_cand, 3),
                                         evaluate=round(t_end - t_eval, 3))
            improvement = (mean - mean_n) / max(mean, 1e-12)
            row = dict(iteration=it, mean_mm=round(mean_n, 4), rmse_mm=round(rmse_n, 4), keypoints=new.count,
                       added=int(len(picked)), removed=removed, seconds=round(time.perf_counter() - t0, 3),
                       smoothing_frames=float(np.median(np.asarray(asig)[is_added] if np.ndim(asig) else asig)),
                       **info)
            if mean_n >= mean:
                row["rejected"] = True
                iterations.append(row)
                report.info(f"iteration {it}: error rose to {mean_n:.3f} mm; keeping the previous key points")
                break
            kp, model, P, dist, err, mean, rmse = new, model_n, P_n, dist_n, err_n, mean_n, rmse_n
            iterations.append(row)
            report.info(f"iteration {it}: +{len(picked)} -{removed} -> {kp.count} key points, mean {mean:.3f} mm, "
                        f"rmse {rmse:.3f} mm ({row['seconds']:.1f} s)")
            bar.update()
            if improvement < ins.tolerance:
                break

    if s.surface_projection:
        t0 = time.perf_counter()
        P, dist = tr.project(P)
        m_p, r_p = tr.stats(dist)
        iterations.append(dict(iteration=iterations[-1]["iteration"] + 1, stage="surface projection",
                               mean_mm=round(m_p, 4), rmse_mm=round(r_p, 4), keypoints=kp.count, added=0, removed=0,
                               seconds=round(time.perf_counter() - t0, 3)))

    carried = carried_err = None
    if carry is not None:
        C = np.ascontiguousarray(carry, np.float32).reshape(-1, 3)
        Cw = wp.array(C, dtype=wp.vec3, device=device)
        c_lift = tr.lift(C, carry_normals, carry_lips)
        Pc = np.concatenate([deform(Cw, frames_of(model, a, b), device=device, point_lift=c_lift).numpy()
                             for a, b in tr.scan_index.ranges()])
        if s.surface_projection:
            Pc, carried_err = tr.project(Pc, reference=C)
        else:
            carried_err = tr.distance(Pc)
        Pc[tr.ref] = C
        carried = Pc.astype(np.float32)
    # landmarks pruned on the way stay in the output (ids for transfer), never marked as used
    gone = ~np.isin(landmarks.ids, kp.ids)
    if gone.any():
        kp = KeyPointSet(np.concatenate([kp.ref, landmarks.ref[gone]]),
                         np.concatenate([kp.frames, landmarks.frames[:, gone]], axis=1),
                         np.concatenate([kp.valid, np.zeros((tr.T, int(gone.sum())), bool)], axis=1),
                         np.concatenate([kp.ids, landmarks.ids[gone]]), kp.origin + ["landmark"] * int(gone.sum()))
    # positions of every key point in every frame: the fitted ones where valid, the deformation elsewhere
    k_lift = tr.lift(kp.ref)
    Kdef = np.stack([evaluate_numpy(model, kp.ref, t, point_lift=k_lift) for t in range(tr.T)])
    kpos = np.where(kp.valid[..., None], kp.frames, Kdef).astype(np.float32)
    kconf = kp.valid.astype(np.float32)
    if capture.keypoint_confidence is not None:
        col = {int(i): c for c, i in enumerate(capture.keypoint_ids)}
        for m, (i, o) in enumerate(zip(kp.ids, kp.origin)):
            if o == "landmark" and int(i) in col:
                kconf[:, m] *= np.asarray(capture.keypoint_confidence, np.float32)[:, col[int(i)]]
    return TrackResult(times=capture.times, points=P.astype(np.float32), error=dist.astype(np.float32), keypoints=kpos,
                       keypoint_ids=kp.ids, keypoint_origin=list(kp.origin), keypoint_valid=kp.valid,
                       keypoint_confidence=kconf,
                       iterations=iterations, topology=capture.topology, settings_json=s.to_json(), device=device,
                       seconds=time.perf_counter() - t_start,
                       head_rotation=tr.head_R if tr.use_head else None,
                       head_translation=tr.head_t if tr.use_head else None,
                       carried=carried, carried_error=None if carried_err is None else carried_err.astype(np.float32))


def vertex_normals(points: np.ndarray, triangles: np.ndarray, *, device: str) -> np.ndarray:
    """Area-weighted unit vertex normals (T, N, 3) float32 of points (T, N, 3) on triangles (F, 3)."""
    T, N, _ = points.shape
    p = wp.array(np.ascontiguousarray(points, np.float32), dtype=wp.vec3, device=device)
    tri = wp.array(np.ascontiguousarray(triangles, np.int32), dtype=wp.vec3i, device=device)
    flat = np.asarray(triangles, np.int64).reshape(-1)
    order = np.argsort(flat, kind="stable")                     # each vertex's triangles, in triangle order
    start = np.concatenate([[0], np.cumsum(np.bincount(flat, minlength=N)[:N])]).astype(np.int32)
    inc = wp.array((order // 3).astype(np.int32), dtype=wp.int32, device=device)
    out = wp.empty((T, N), dtype=wp.vec3, device=device)
    wp.launch(_geo.vertex_normals, dim=(T, N), inputs=[p, tri, wp.array(start, dtype=wp.int32, device=device), inc],
              outputs=[out], device=device)
    wp.launch(_geo.normalize_vec3, dim=(T, N), inputs=[out], device=device)
    return out.numpy()
