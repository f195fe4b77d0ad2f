"""Automatic key-point insertion (paper section 5): candidates, temporal filter, GMM refinement.

Shapes: T frames, N reference points, C candidates, K selected candidates. Lengths in stage units.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from .device import gpu_lanes
from .kernels import geometry as _geo
from .kernels import gmm as _g
from .kernels import nearest as _n
from .keypoints import KeyPointSet
from .nearest import FrameIndex, PointIndex
from .registration import patch_pairs, register_rigid
from .settings import InsertionSettings, RegistrationSettings

__all__ = ["inlier_mask", "select_candidates", "refine_candidates", "prune", "gather_within", "frame_points",
           "normal_part", "tangential_rms", "StillSurfaceTest"]

# GPU threads that share one centre's neighbours (count_within, neighbourhood_correlation): they walk its cells
# together, so a warp holds one centre's lanes instead of 32 centres' walks
COUNT_LANES = 32
# threads that move one patch's rows to its common frame (patch_sources, patch_targets): neighbouring rows, a warp
PATCH_LANES = 32


def _lanes(dev: str) -> int:
    """Threads per centre of the neighbourhood walks (warpface.device.gpu_lanes)."""
    return gpu_lanes(dev, COUNT_LANES)


def _neighbourhood(index: PointIndex, values: np.ndarray, queries: np.ndarray, radius: float):
    dev = index.device
    C = len(queries)
    s = wp.zeros(C, dtype=float, device=dev)
    m = wp.zeros(C, dtype=float, device=dev)
    c = wp.zeros(C, dtype=wp.int32, device=dev)
    wp.launch(_n.neighbourhood_stats, dim=C, inputs=[index.grid_for(radius).id, index.points,
                                                     wp.array(values.astype(np.float32), dtype=float, device=dev),
                                                     wp.array(queries.astype(np.int32), dtype=wp.int32, device=dev), float(radius)],
              outputs=[s, m, c], device=dev)
    return s.numpy(), m.numpy(), c.numpy()


def inlier_mask(ref_index: PointIndex, spacing: float, min_neighbours: int = 5) -> np.ndarray:
    """(N,) bool: reference points with at least ``min_neighbours`` others within 3 spacings (not stray outliers)."""
    n = len(ref_index.points_np)
    _, _, count = _neighbourhood(ref_index, np.ones(n, np.float32), np.arange(n), 3.0 * spacing)
    return count > min_neighbours


def select_candidates(ref_index: PointIndex, error: np.ndarray | wp.array, eligible: np.ndarray, ref_frame: int,
                      s: InsertionSettings, radius: float, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Reference-point indices (K,) of new key points, and counts of each stage.

    error: the (T, N) error field, on the host or as a Warp array (T * N,) float on the index's device (where it
    stays: only each point's mean comes back). eligible: (N,) bool. Sections 5.2 (neighbourhood error sum above the
    mean, a local maximum of the smoothed error among candidates) and 5.3 (temporal correlation with neighbours
    above the mean).
    """
    N = ref_index.points_np.shape[0]
    T = error.size // N if isinstance(error, wp.array) else error.shape[0]
    frames = np.array([t for t in range(T) if t != ref_frame])
    dev = ref_index.device
    frames_wp = wp.array(frames.astype(np.int32), dtype=wp.int32, device=dev)
    if isinstance(error, wp.array):
        values = error.reshape((T, N))
        mean_error = wp.empty(N, dtype=float, device=dev)
        wp.launch(_n.frames_mean, dim=N, inputs=[values, frames_wp], outputs=[mean_error], device=dev)
        E = mean_error.numpy()
    else:
        values = None
        E = error[frames].mean(0)
    pool = np.flatnonzero(eligible)
    C = min(s.candidates, len(pool))
    cand = np.sort(rng.choice(pool, size=C, replace=False))
    info = {"sampled": int(C)}
    if s.selection == "random":
        pick = rng.choice(cand, size=min(s.max_new, C), replace=False)
        info["selected"] = len(pick)
        return np.sort(pick), info
    total, _, count = _neighbourhood(ref_index, E, cand, radius)
    mean = total / np.maximum(count, 1)
    keep = total > total.mean()
    # local maximum of the smoothed error among candidates within R: one key point per error peak
    order = np.argsort(-mean)
    pos = ref_index.points_np[cand]
    taken = np.zeros(C, bool)
    suppressed = ~keep
    for o in order:
        if suppressed[o]:
            continue
        taken[o] = True
        suppressed |= np.linalg.norm(pos - pos[o], axis=1) <= radius
    sel = np.flatnonzero(taken)
    info["above_threshold"] = int(keep.sum())
    info["local_maxima"] = int(len(sel))
    if s.temporal_filter and len(sel) > 1 and len(frames) > 2:
        series = wp.empty((N, len(frames)), dtype=float, device=dev)      # each point's, standardised
        if values is None:
            values = wp.array(np.ascontiguousarray(error, np.float32), dtype=float, device=dev)
        wp.launch(_n.standardise_series, dim=N, inputs=[values.reshape((T, N)), frames_wp], outputs=[series],
                  device=dev)
        lanes = _lanes(dev)
        acc = wp.zeros((len(sel), lanes), dtype=float, device=dev)
        k = wp.zeros((len(sel), lanes), dtype=float, device=dev)
        wp.launch(_n.neighbourhood_correlation, dim=(len(sel), lanes),
                  inputs=[ref_index.grid_for(radius).id, ref_index.points, series,
                          wp.array(cand[sel].astype(np.int32), dtype=wp.int32, device=dev), float(radius)],
                  outputs=[acc, k], device=dev)
        acc, k = acc.numpy().sum(1), k.numpy().sum(1)
        c = np.where(k > 0, acc / np.maximum(k, 1), np.float32(0.0))
        sel = sel[c >= c.mean()]
        info["temporal"] = int(len(sel))
    sel = sel[np.argsort(-total[sel])][: s.max_new]
    info["selected"] = int(len(sel))
    return np.sort(cand[sel]), info


def gather_within(index: PointIndex, centres: np.ndarray, groups: np.ndarray, radius: float, cap: int, *,
            on_device: bool = False):
    """Indices (sum take,) int32 of an even subsample (at most ``cap``) of the points within radius of each centre
    (P, 3), numpy or (on_device) a Warp array; with start (P + 1,) and take (P,), the subsample of each centre.
    """
    dev = index.device
    P = len(centres)
    c = wp.array(centres.astype(np.float32), dtype=wp.vec3, device=dev)
    g = wp.array(groups.astype(np.int32), dtype=wp.int32, device=dev)
    grid = index.grid_for(radius)
    lanes = _lanes(dev)
    count = wp.zeros((P, lanes), dtype=wp.int32, device=dev)
    wp.launch(_g.count_within, dim=(P, lanes), inputs=[grid.id, index.points, c, g, float(radius)],
              outputs=[count], device=dev)
    n = count.numpy().sum(1, dtype=np.int64)
    stride = np.maximum(1, -(-n // cap))
    take = np.where(n > 0, -(-n // stride), 0)
    start = _starts(take)
    out = wp.zeros(max(int(start[-1]), 1), dtype=wp.int32, device=dev)
    # one block of lanes a centre; a CPU runs a block as one thread, so there one lane walks each ball
    gl = lanes if wp.get_device(dev).is_cuda else 1
    wp.launch(_g.gather_within, dim=(P, gl), block_dim=gl,
              inputs=[grid.id, index.points, c, g, float(radius),
                      wp.array(stride.astype(np.int32), dtype=wp.int32, device=dev),
                      wp.array(start, dtype=wp.int32, device=dev), gl], outputs=[out], device=dev)
    return (out[: int(start[-1])] if on_device else out.numpy()[: start[-1]]), start, take


def refine_candidates(picked: np.ndarray, ref_index: PointIndex, scan_index, deformed: np.ndarray | wp.array,
                      ref_frame: int, s: InsertionSettings, rs: RegistrationSettings, radius: float):
    """Place each picked reference point in every frame (section 5.4).

    picked (K,) reference indices; scan_index: the FrameIndex of every frame's scan; deformed: the current
    D(F^0 -> F^t) of the reference points, (T, N, 3) on the host or a Warp array (T, N) vec3 on the index's
    device (the patches are then built there, and only the picked points come back).
    Returns positions (T, K, 3) float64 and valid (T, K) bool (False where the registration found too little
    overlap: occlusion, holes, parted lips).
    """
    T = deformed.shape[0]
    K = len(picked)
    frames = np.array([t for t in range(T) if t != ref_frame])
    pos = np.zeros((T, K, 3))
    valid = np.ones((T, K), bool)
    pos[ref_frame] = ref_index.points_np[picked]
    if K == 0 or len(frames) == 0:
        return pos, valid
    centres = frame_points(deformed, frames, picked)
    flat_c = centres.reshape(-1, 3)
    flat_g = np.repeat(frames, K)
    if s.refine == "nearest":
        d, idx = scan_index.nearest(flat_c, flat_g)
        pos[frames] = scan_index.points_np[idx].reshape(len(frames), K, 3)
        return pos, valid
    rot = None
    if rs.coarse > 0:
        # a wider patch sees more of the face's shape (the chin's curve under skin that slides), and starts the
        # R patch where it lands
        shift_c, rot_c, good_c = _register_level(picked, ref_index, scan_index, deformed, frames, flat_c, rot,
                                                 rs.coarse * radius, rs, ref_frame, iterations=2 * rs.iterations)
        # a coarse patch that found too little overlap leaves its key point's estimate as it was
        flat_c = flat_c + np.where(good_c[:, None], shift_c, 0.0)
        rot = np.where(good_c[:, None, None], rot_c, np.eye(3))
    shift, _, good = _register_level(picked, ref_index, scan_index, deformed, frames, flat_c, rot, radius, rs,
                                     ref_frame)
    pos[frames] = (flat_c + shift).reshape(len(frames), K, 3)
    valid[frames] = good.reshape(len(frames), K)
    return pos, valid


def frame_points(deformed: np.ndarray | wp.array, frames: np.ndarray, picked: np.ndarray) -> np.ndarray:
    """The deformed reference points ``picked`` (K,) in ``frames`` (T',): (T', K, 3) on the host. deformed: (T, N, 3)
    numpy or a Warp array (T, N) vec3 (only the picked points come back).
    """
    if not isinstance(deformed, wp.array):
        return np.asarray(deformed)[frames][:, picked]
    dev = deformed.device
    out = wp.empty((len(frames), len(picked)), dtype=wp.vec3, device=dev)
    wp.launch(_geo.gather_frame_points, dim=(len(frames), len(picked)),
              inputs=[deformed, wp.array(np.asarray(frames, np.int32), dtype=wp.int32, device=dev),
                      wp.array(np.asarray(picked, np.int32), dtype=wp.int32, device=dev)], outputs=[out], device=dev)
    return out.numpy()


def normal_part(shift: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The part (..., 3) of ``shift`` (..., 3) along the unit ``normals`` (..., 3)."""
    return (shift * normals).sum(-1, keepdims=True) * normals


def tangential_rms(shift: np.ndarray, normals: np.ndarray, valid: np.ndarray) -> float:
    """Root mean square of the tangential part of ``shift`` (..., 3) (what is left after ``normal_part``) over the
    entries where ``valid`` (...) is True; 0 with none.
    """
    t = shift - normal_part(shift, normals)
    return float(np.sqrt((t[valid] ** 2).sum(-1).mean())) if valid.any() else 0.0


class StillSurfaceTest:
    """How far the patch registration of section 5.4 slides along a surface that did not move: the picks'
    reference patches, taken from every second reference point, registered onto the other half of the reference
    scan from their true place. Whatever tangential shift comes out is the registration's own noise at this point
    density (the sampling, the scan's noise, a patch whose shape cannot hold it), which the nearest-point error
    cannot tell from sliding skin.

    ref_points (N, 3) float32 stage units; colours: the reference scan's (N,) luminance or None.
    """

    def __init__(self, ref_points: np.ndarray, *, device: str, colours: np.ndarray | None = None):
        P = np.ascontiguousarray(ref_points, np.float32)
        self.source = P[0::2]
        halves = [self.source, P[1::2]]
        self.index = PointIndex(self.source, device=device)
        self.scans = FrameIndex(halves, device=device,
                                colours=None if colours is None else [colours[0::2], colours[1::2]])
        self.still = np.stack([self.source, self.source])

    def slide(self, picks: np.ndarray, s: InsertionSettings, rs: RegistrationSettings, radius: float) -> float:
        """The rms tangential miss (stage units) of the registrations of the reference points nearest ``picks``
        (K, 3), scaled to the whole scan's density: half the points lie sqrt(2) times as far apart, and the miss
        grows with the spacing (1.4-1.6x per halving on an ICT face of 20,000 points).
        """
        _, near = self.index.nearest(np.asarray(picks, np.float32))
        near = near.numpy()
        pos, valid = refine_candidates(near, self.index, self.scans, self.still, 0, s, rs, radius)
        _, idx = self.scans.nearest(pos[1], np.ones(len(near), np.int64))
        normals = self.scans.normals_np()[idx].astype(np.float64)
        return tangential_rms(pos[1] - self.source[near], normals, valid[1]) / np.sqrt(2.0)


def _register_level(picked, ref_index, scan_index, deformed, frames, flat_c, rot, radius, rs, ref_frame,
                    iterations=None):
    """One patch scale of section 5.4: (shift (P, 3), rotation (P, 3, 3), good (P,)) of every frame x pick pair,
    P = frames x picks, centred at flat_c (P, 3) with the deformed source patch turned by rot (P, 3, 3), or not
    turned where rot is None. deformed: the deformed reference points, (T, N, 3) numpy or a Warp array (T, N).
    Where the scans have colours and rs.colour > 0, the patches are registered in position and colour.
    """
    K = len(picked)
    src_cap, tgt_cap = rs.patch_points
    flat_g = np.repeat(frames, K)
    # source: the reference neighbourhood of each pick, carried by the current deformation (same crop in every frame)
    src_idx, src_start, _ = gather_within(ref_index, ref_index.points_np[picked], np.full(K, -1), radius, src_cap,
                                    on_device=True)
    # target: the scan of that frame within 2R of the current estimate (gathered, and moved to the patch frame, on
    # the device)
    tgt_points, tgt_idx, tgt_start, tgt_colours = scan_index.gather_points(flat_c, flat_g, 2.0 * radius, tgt_cap,
                                                                           gather_within)
    # patch p = f K + k: frame frames[f], pick k; its points are contiguous, patches in order
    m = np.tile(np.diff(src_start).astype(np.int64), len(frames))
    n = np.diff(tgt_start).astype(np.int64)
    ok = (m >= 8) & (n >= 8)
    # a patch with too little overlap keeps one source point at its centre and one target far away: it finds none
    m_out, n_out = np.where(ok, m, 1), np.where(ok, n, 1)
    dev = ref_index.device
    bad = wp.array((~ok).astype(np.int32), dtype=wp.int32, device=dev)
    src, src_patch = _patch_sources(deformed, frames, src_idx, src_start, picked, rot, radius, bad, m_out, dev)
    tgt, tgt_patch = _launch_rows(_g.patch_targets, n_out, dev, [
        tgt_points, tgt_idx, wp.array(tgt_start.astype(np.int32), dtype=wp.int32, device=dev),
        wp.array(_starts(n_out), dtype=wp.int32, device=dev),
        wp.array(np.ascontiguousarray(flat_c, np.float64), dtype=wp.vec3d, device=dev), bad, float(radius)])
    src_c = tgt_c = None
    if rs.colour > 0 and tgt_colours is not None:
        # a textured capture: each row's colour beside its position (the reference frame's for the sources)
        src_c = _patch_values(scan_index.frame_colours(ref_frame), src_idx, src_start, K, m_out, bad, dev)
        tgt_c = _patch_values(tgt_colours, tgt_idx, tgt_start, 0, n_out, bad, dev)
    pp = patch_pairs(src, src_patch, m_out, tgt, tgt_patch, n_out, src_colour=src_c, tgt_colour=tgt_c)
    # sigma never drops below the spacing of the subsampled patches (in units of R), where the mixture breaks up
    spacing = max(scan_index.cell / 3.0 / radius, np.sqrt(np.pi * 4.0 / tgt_cap), np.sqrt(np.pi / src_cap))
    sig = tuple(max(x, 0.5 * spacing) for x in rs.sigmas)
    R, tr, inl = register_rigid(pp, sig, iterations=iterations or rs.iterations, accel=rs.accel, stiffness=rs.stiffness,
                              reach=rs.reach, colour=rs.colour)
    good = ok & (inl >= rs.min_inliers) & (np.linalg.norm(tr, axis=1) <= 0.5)
    return tr * radius, R if rot is None else np.einsum("pij,pjk->pik", R, rot), good


def _patch_values(values: wp.array, index: wp.array, start: np.ndarray, per: int, counts: np.ndarray,
                  bad: wp.array, dev: str) -> wp.array:
    """Each patch row's value (sum counts,) float32 (kernels.gmm.patch_values): values[index[start[q] + i]] for row
    i of patch p, q = p % per (sources) or p (per = 0, targets).
    """
    total = int(np.sum(counts))
    out = wp.empty(max(total, 1), dtype=float, device=dev)
    if len(counts):
        wp.launch(_g.patch_values, dim=(len(counts), PATCH_LANES),
                  inputs=[values, index, wp.array(np.asarray(start, np.int32), dtype=wp.int32, device=dev), int(per),
                          wp.array(_starts(counts), dtype=wp.int32, device=dev), bad, PATCH_LANES], outputs=[out],
                  device=dev)
    return out[:total]


def _starts(counts: np.ndarray) -> np.ndarray:
    """(P + 1,) int32 offsets of segments of counts (P,)."""
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)


def _launch_rows(kernel, counts: np.ndarray, dev: str, inputs: list):
    """Rows (sum counts,) vec3 and their patch (sum counts,) int32 written by a patch kernel (kernels.gmm
    patch_sources, patch_targets) launched over (P, PATCH_LANES) with ``inputs`` and the lane count.
    """
    total = int(np.sum(counts))
    out = wp.empty(max(total, 1), dtype=wp.vec3, device=dev)
    patch = wp.empty(max(total, 1), dtype=wp.int32, device=dev)
    if len(counts):
        wp.launch(kernel, dim=(len(counts), PATCH_LANES), inputs=inputs + [PATCH_LANES], outputs=[out, patch],
                  device=dev)
    return out[:total], patch[:total]


def _patch_sources(deformed, frames, src_idx, src_start, picked, rot, radius, bad, m_out, dev):
    """The source rows of every frame x pick patch (kernels.gmm.patch_sources), from the deformed reference points
    (T, N, 3): on the device where they are a Warp array (T, N) already, else only the points the patches use are
    copied there.
    """
    start = np.asarray(src_start, np.int64)
    if isinstance(deformed, wp.array):
        points, index, pick = deformed, src_idx, np.asarray(picked, np.int32)
    else:
        idx = src_idx.numpy()
        used, inverse = np.unique(np.concatenate([idx[: start[-1]], picked]), return_inverse=True)
        points = wp.array(np.ascontiguousarray(deformed[:, used], np.float32), dtype=wp.vec3, device=dev)
        index, pick = inverse[: start[-1]].astype(np.int32), inverse[start[-1]:].astype(np.int32)
        index = wp.array(index if len(index) else np.zeros(1, np.int32), dtype=wp.int32, device=dev)
    turned = rot is not None
    rotation = wp.array(np.ascontiguousarray(rot, np.float64) if turned else np.zeros((1, 3, 3)), dtype=wp.mat33d,
                        device=dev)
    return _launch_rows(_g.patch_sources, m_out, dev, [
        points, wp.array(np.asarray(frames, np.int32), dtype=wp.int32, device=dev), index,
        wp.array(start.astype(np.int32), dtype=wp.int32, device=dev), wp.array(pick, dtype=wp.int32, device=dev),
        rotation, int(turned), bad, wp.array(_starts(m_out), dtype=wp.int32, device=dev), float(radius)])


def prune(new: KeyPointSet, previous_count: int, error: np.ndarray, *, keep_landmarks: bool) -> tuple[KeyPointSet, int]:
    """Section 5.5: drop the existing key points whose error exceeds the largest error of the new ones.

    new: the key points after insertion, the first ``previous_count`` of them the existing ones; error (M,) each
    key point's mean distance to the scans. Never drops a frame below a solvable fit (8 key points). Returns the
    kept set and how many were dropped.
    """
    is_new = np.arange(new.count) >= previous_count
    thresh = error[is_new].max() if is_new.any() else np.inf
    drop = (~is_new) & (error > thresh)
    if keep_landmarks:
        drop &= ~new.is_landmark()
    if not (new.valid[:, ~drop].sum(1) >= 8).all():
        return new, 0
    return new.subset(~drop), int(drop.sum())
