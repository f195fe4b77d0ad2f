"""Tracking an artist's template mesh instead of the raw scan points.

The template (a Mesh with its own landmarks, ids matching the capture's key points) is first fitted to the
reference frame's scan: a landmark RBF, then the section 5 key-point insertion with the template as F^0 and the
scan as the only other frame, then a smooth non-rigid ICP along the scan normals (:func:`conform`). The capture is
then tracked as usual and the fitted template follows the same final deformation (``track(carry=...)``; where the
lips touch, each vertex goes with its lip along the mesh, ``TrackSettings.template_lips``) and surface projection,
then the same ICP onto every frame's scan (``TrackSettings.template_conform_mm``). The result has the template's
topology and UVs.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from .capture import Capture, Topology, TrackResult
from .errors import WarpfaceError
from .lips import lip_labels
from .progress import Reporter
from .settings import InsertionSettings, RBFSettings, TrackSettings

__all__ = ["fit_to_scan", "conform", "track_template"]

FIT_REACH_MM = 10.0


def fit_to_scan(points: np.ndarray, landmarks: np.ndarray, scan: np.ndarray, scan_keypoints: np.ndarray, *,
                device: str, seed: int = 0, iterations: int = 4, mm_per_unit: float = 10.0,
                head_motion: bool = False) -> np.ndarray:
    """Points (V, 3) of a surface with landmarks (L, 3), deformed onto ``scan`` (N, 3) whose matching key points
    are scan_keypoints (L, 3) (NaN: not used). Thin-plate landmark RBF with an affine term, then key-point insertion
    against the scan, then a snap onto its tangent planes (a two-frame capture through :func:`warpface.track`).
    head_motion: estimate a rigid motion first (the transfer's source-onto-target fit uses it).
    Returns (V, 3) float64, stage units."""
    from .track import track
    ok = np.isfinite(landmarks).all(1) & np.isfinite(scan_keypoints).all(1)
    if ok.sum() < 4:
        raise WarpfaceError(f"the template fit needs at least 4 landmarks seen in both, found {int(ok.sum())}")
    cap = Capture(path="<template fit>", scan_prim="template", keypoints_prim="landmarks", times=np.array([0.0, 1.0]),
                  scans=[np.asarray(points, np.float32), np.asarray(scan, np.float32)],
                  keypoints=np.stack([landmarks[ok], scan_keypoints[ok]]).astype(np.float32),
                  keypoint_ids=np.flatnonzero(ok).astype(np.int64), reference=0, meters_per_unit=mm_per_unit / 1000.0)
    st = TrackSettings(device=device, keypoint_smoothing_frames=0.0, surface_projection=True, head_motion=head_motion,
                       # two identities with closed lips: no lip split, which is for a mouth that opens over time;
                       # the landmarks interpolated exactly (the tracker's landmark smoothing is for noise over time)
                       rbf=RBFSettings(kernel="thin_plate", affine=True, smoothing=0.0, lip_split_mm=0.0,
                                       landmark_smoothing=0.0),
                       insertion=InsertionSettings(iterations=iterations, seed=seed, temporal_filter=False))
    return track(cap, st).points[1].astype(np.float64)


def conform(points: np.ndarray, triangles: np.ndarray, scan: np.ndarray, *, device: str, rounds: int = 8,
            smoothing: int = 10, max_step: float | None = None, min_reach: float = 0.0,
            return_distance: bool = False):
    """Close the remaining gap between a fitted mesh (V, 3) and a scan (N, 3): a few rounds of non-rigid ICP in which
    every vertex moves along its nearest scan point's normal onto that point's tangent plane, with the moves
    smoothed over the mesh (``smoothing`` umbrella passes) so neighbours travel together and nothing slides.
    Vertices whose nearest scan point is further than ``max_step`` (default: 8 scan spacings) are where the scan
    has nothing (the back of the head) and only follow their neighbours; stray scan points (5 or fewer others
    within 3 spacings) are left out; min_reach (stage units) raises that
    default limit to at least this. Returns (V, 3) float64, and with
    return_distance also each vertex's final distance to the scan (V,) float32 (from the same index)."""
    from .insertion import inlier_mask
    from .nearest import PointIndex
    P = np.asarray(points, np.float64).copy()
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    deg = np.bincount(edges[:, 0], minlength=len(P)).astype(np.float64)
    S = np.asarray(scan, np.float32)
    idx = PointIndex(S, device=device)
    # a stray point (a capture's outliers) has no skin around it and a meaningless normal: a vertex where the
    # scan has nothing, under the chin, snapped onto one's plane 13-15 mm off the face (RESULTS.md "Session 10")
    keep = inlier_mask(idx, idx.cell / 3.0)
    if 0 < keep.sum() < len(S):
        S = S[keep]
        idx = PointIndex(S, device=device)
    normals = idx.normals().numpy().astype(np.float64)
    S = S.astype(np.float64)
    limit = float(max_step) if max_step else max(8.0 * idx.cell / 3.0, float(min_reach))
    for _ in range(rounds):
        d, j = idx.nearest(P.astype(np.float32))
        d, j = d.numpy(), j.numpy()
        n = normals[j]
        move = -(((P - S[j]) * n).sum(1))[:, None] * n
        w = (d <= limit).astype(np.float64)
        move *= w[:, None]
        for _ in range(smoothing):
            # umbrella passes that keep the measured moves as anchors
            acc = np.zeros_like(move)
            np.add.at(acc, edges[:, 0], move[edges[:, 1]])
            avg = acc / np.maximum(deg, 1)[:, None]
            move = np.where(w[:, None] > 0, 0.5 * (move + avg), avg)
        P += move
    if return_distance:
        return P, idx.nearest(P.astype(np.float32))[0].numpy()
    return P


def track_template(capture: Capture, template: dict, settings: TrackSettings | None = None, *,
                   quiet: bool = True) -> tuple[TrackResult, TrackResult]:
    """Track ``capture`` and carry the fitted ``template`` through it.

    template: dict(points (V, 3), landmarks (L, 3), ids (L,), topology (counts, indices) or None, st (values,
    interpolation, indices) or None) in the capture's units (see warpface.usd.read_target).
    Returns (template result: points (T, V, 3) with the template's topology and UVs, scan result)."""
    from .device import resolve_device
    from .track import track
    s = settings or TrackSettings()
    if capture.keypoints is None:
        from .landmarks import detect_keypoints
        detect_keypoints(capture, device=resolve_device(s.device))
    if template["topology"] is None:
        raise WarpfaceError("the template must be a Mesh (its topology is what gets animated)")
    pos = {int(i): k for k, i in enumerate(capture.keypoint_ids)}
    shared = [k for k, i in enumerate(template["ids"]) if int(i) in pos]
    if len(shared) < 4:
        raise WarpfaceError(f"template landmark ids match only {len(shared)} of the capture's key-point ids "
                            f"({len(capture.keypoint_ids)}); expected at least 4")
    tl = template["landmarks"][shared].astype(np.float64)
    ck = capture.keypoints[capture.reference][[pos[int(template["ids"][k])] for k in shared]].astype(np.float64)
    dev = resolve_device(s.device)
    fitted = fit_to_scan(template["points"], tl, capture.scans[capture.reference], ck, device=dev,
                         seed=s.insertion.seed, mm_per_unit=capture.mm_per_unit)
    topo = Topology(np.asarray(template["topology"][0], np.int32), np.asarray(template["topology"][1], np.int32))
    tri = topo.triangles()
    # at the reference the scan is the template's only data: lighter smoothing, more rounds, and a reach of at
    # least FIT_REACH_MM (a dense scan's 8 spacings left the top of public-smile's forehead 8 mm off) take the
    # fit's distance to the true surface from 0.29-0.36 mm to 0.22-0.26 per vertex (RESULTS.md "Session 8")
    fitted = conform(fitted, tri, capture.scans[capture.reference], device=dev, rounds=16, smoothing=3,
                     min_reach=FIT_REACH_MM / capture.mm_per_unit)
    normals = trimesh.Trimesh(fitted, tri, process=False).vertex_normals
    # where the lips touch, the mesh says which lip each vertex belongs to: its surface paths (the lips meet only
    # at the corners), and where the landmarks cannot say, its normals (warpface.lips). The fit can fold one lip
    # over the other, flipping normals: by normals alone 524-554 edges spanned the bench's open mouths, stretched
    # past 3x, against 61-92 by mesh and 23-90 on the true face (RESULTS.md "Sessions 10-11")
    ids = np.asarray(template["ids"])[shared]
    labels = lip_labels(template["points"], tri, template["landmarks"][shared], ids) \
        if s.template_lips == "mesh" else None
    scan_result = track(capture, s, quiet=quiet, carry=fitted, carry_normals=normals, carry_lips=labels)
    uvs = None
    if template.get("st") is not None:
        vals, interp, idx = template["st"]
        uvs = dict(values=vals, interpolation=interp, indices=idx)
    if s.template_conform_mm > 0:
        # the carried template closes its remaining gap to every frame's scan along the scan normals, smoothed
        # over the mesh (the per-point projection stops at 2 mm and cannot see the mesh); moves no vertex along
        # the skin. Inner lips that the open mouth shows are where it matters (RESULTS.md)
        with Reporter(quiet).bar(capture.frames - 1, "conforming the template") as bar:
            for t in range(capture.frames):
                if t == capture.reference:
                    continue
                Pt, dist = conform(scan_result.carried[t], tri, capture.scans[t], device=dev,
                                   max_step=s.template_conform_mm / capture.mm_per_unit, return_distance=True)
                scan_result.carried[t] = Pt.astype(np.float32)
                scan_result.carried_error[t] = dist
                bar.update()
    res = dataclasses.replace(scan_result, points=scan_result.carried, error=scan_result.carried_error,
                              topology=topo, uvs=uvs, carried=None, carried_error=None)
    return res, scan_result
