"""Tracking an artist's template mesh instead of the raw scan points: a stage before and one after tracking.

Before (:func:`fit_template`): the template (a Mesh with its own landmarks, ids matching the capture's key
points) is fitted to the reference frame's scan: with ``TemplateSettings.fit`` 'wrap', an optimal-step non-rigid
ICP with the landmarks as constraints (:mod:`warpface.wrap`), which keeps each vertex on its anatomical
counterpart; with 'track', a landmark RBF, then the section 5 key-point insertion with the template as F^0 and the
scan as the only other frame, which keeps contact but lets vertices slide to the nearest scan points. Either way a
smooth non-rigid ICP along the scan normals closes the last gap (:func:`conform`). After (:func:`carry_template`): the fitted template follows the tracker's final deformation
(where the lips touch, each vertex goes with its lip along the mesh, ``TemplateSettings.lips``) and surface
projection, then the same ICP onto every frame's scan (``TemplateSettings.conform_mm``). The result has the
template's topology and UVs.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import trimesh

from . import ibug
from .capture import Capture
from .errors import WarpfaceError
from .geometry import Topology, UVSet
from .lips import lip_labels
from .progress import Reporter
from .rbf import deform, fit_rbf
from .scene import FaceMesh
from .settings import (
    HeadMotionSettings,
    InsertionSettings,
    RBFSettings,
    TemplateSettings,
    TemporalSettings,
    TrackSettings,
)
from .tracking import Tracker, TrackResult, track

__all__ = ["FittedTemplate", "fit_to_scan", "conform", "fit_template", "held_landmarks", "carry_template",
           "track_template"]

# at the reference the scan is the template's only data: the fit's conform reaches at least this far (mm), with
# lighter smoothing and more rounds than the per-frame one (a dense scan's 8 spacings left the top of a forehead
# millimetres off)
FIT_REACH_MM = 10.0


@dataclass(frozen=True, eq=False)
class FittedTemplate:
    """A template fitted to a capture's reference frame: points (V, 3) float64 and unit normals (V, 3) in the
    capture's units, the lip of each vertex along the mesh (V,) int8 (+1 upper, -1 lower, 0 unknown) or None, its
    topology and UVs.
    """

    points: np.ndarray
    normals: np.ndarray
    lips: np.ndarray | None
    topology: Topology
    uvs: UVSet | None


def fit_to_scan(points: np.ndarray, landmarks: np.ndarray, scan: np.ndarray, scan_keypoints: np.ndarray, *,
                device: str, seed: int = 0, iterations: int = 4, mm_per_unit: float = 10.0,
                head_motion: bool = False) -> np.ndarray:
    """Points (V, 3) of a surface with landmarks (L, 3), deformed onto ``scan`` (N, 3) whose matching key points
    are scan_keypoints (L, 3) (NaN: not used). Thin-plate landmark RBF with an affine term, then key-point insertion
    against the scan, then a snap onto its tangent planes (a two-frame capture through :func:`warpface.track`).
    head_motion: estimate a rigid motion first (the transfer's source-onto-target fit uses it).
    Returns (V, 3) float64, stage units.
    """
    ok = np.isfinite(landmarks).all(1) & np.isfinite(scan_keypoints).all(1)
    if ok.sum() < 4:
        raise WarpfaceError(f"the template fit needs at least 4 landmarks seen in both, found {int(ok.sum())}")
    cap = Capture(path="<template fit>", scan_prim="template", keypoints_prim="landmarks", times=np.array([0.0, 1.0]),
                  scans=[np.asarray(points, np.float32), np.asarray(scan, np.float32)],
                  keypoints=np.stack([landmarks[ok], scan_keypoints[ok]]).astype(np.float32),
                  keypoint_ids=np.flatnonzero(ok).astype(np.int64), reference=0, meters_per_unit=mm_per_unit / 1000.0)
    st = TrackSettings(device=device, seed=seed, temporal=TemporalSettings(sigma_frames=0.0), surface_projection=True,
                       head_motion=HeadMotionSettings(enabled=head_motion),
                       # two identities with closed lips: no lip split, which is for a mouth that opens over time;
                       # the landmarks interpolated exactly (the tracker's landmark smoothing is for noise over time)
                       rbf=RBFSettings(kernel="thin_plate", affine=True, smoothing=0.0, lip_split_mm=0.0,
                                       landmark_smoothing=0.0),
                       # one other frame: nothing over time to filter, and no landmarks to spare for holding back
                       insertion=InsertionSettings(iterations=iterations, temporal_filter=False, holdout=0.0))
    return track(cap, st).points[1].astype(np.float64)


def conform(points: np.ndarray, triangles: np.ndarray, scan: np.ndarray, *, device: str, rounds: int = 8,
            smoothing: int = 10, max_step: float | None = None, min_reach: float = 0.0,
            return_distance: bool = False):
    """Close the remaining gap between a fitted mesh (V, 3) and a scan (N, 3).

    A few rounds of non-rigid ICP in which every vertex moves along its nearest scan point's normal onto that
    point's tangent plane, with the moves smoothed over the mesh (``smoothing`` umbrella passes) so neighbours
    travel together and nothing slides. Vertices whose nearest scan point is further than ``max_step`` (default: 8
    scan spacings, at least ``min_reach``, stage units) are where the scan has nothing (the back of the head) and
    only follow their neighbours; stray scan points (5 or fewer others within 3 spacings) are left out.
    Returns (V, 3) float64, and with return_distance also each vertex's final distance to the scan (V,) float32.
    """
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
    # scan has nothing would snap onto its plane, far off the face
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


def held_landmarks(ids: np.ndarray) -> np.ndarray | None:
    """(L,) bool of the template landmarks with ids (L,) whose weight the wrap holds through its schedule
    (warpface.wrap.HELD_WEIGHT): every landmark numbered as iBUG but the mouth's (48-67), whose noise would bend the
    lips' vertices across the opening, and markers (ids from 68 up beside iBUG's inner 51, 17-67: dots on the
    forehead, chin or neck, where nothing on smooth skin says how far the face extends); None for another
    numbering (no landmark held: the mouth cannot be told).
    """
    ids = np.asarray(ids)
    lm = ibug.numbered_as_ibug(ids, np.ones(len(ids), bool))
    return None if lm is None else ~np.isin(ids, ibug.MOUTH)      # markers are outside the mouth's ids: held


def fit_template(capture: Capture, template: FaceMesh, settings: TemplateSettings | None = None, *, device: str,
                 seed: int = 0, report: Reporter | None = None) -> FittedTemplate:
    """The template (in the capture's units) fitted to the capture's reference frame, with its lip labels."""
    s = settings or TemplateSettings()
    if template.topology is None:
        raise WarpfaceError("the template must be a Mesh (its topology is what gets animated)")
    if capture.keypoints is None:
        raise WarpfaceError(f"{capture.path}: the template fit needs the capture's key points")
    # optional key points (a detected chin) place nothing: the tracker uses them only where the scans' motion says
    # they help, which one frame cannot say
    optional = set() if capture.optional_keypoints is None else {int(i) for i in capture.optional_keypoints}
    pos = {int(i): k for k, i in enumerate(capture.keypoint_ids) if int(i) not in optional}
    shared = [k for k, i in enumerate(template.ids) if int(i) in pos]
    if len(shared) < 4:
        raise WarpfaceError(f"template landmark ids match only {len(shared)} of the capture's key-point ids "
                            f"({len(capture.keypoint_ids)}); expected at least 4")
    tl = template.landmarks[shared].astype(np.float64)
    ck = capture.keypoints[capture.reference][[pos[int(template.ids[k])] for k in shared]].astype(np.float64)
    tri = template.topology.triangles()
    if s.fit == "wrap":
        from .wrap import STIFFNESS, wrap_to_scan
        rounds = 3
        with (report or Reporter(True)).bar(len(STIFFNESS) * rounds, "wrapping the template") as bar:
            fitted = wrap_to_scan(template.points, tri, tl, ck, capture.scans[capture.reference], device=device,
                                  iterations=rounds, held=held_landmarks(template.ids[shared]),
                                  coverage=s.coverage, progress=bar.update)
    elif s.fit == "landmarks":
        # a thin-plate spline with an affine term reproduces any affine difference of proportions exactly, and
        # bends no more than the landmarks ask
        seen = int((np.isfinite(tl).all(1) & np.isfinite(ck).all(1)).sum())   # fit_rbf leaves the others out
        if seen < 4:
            raise WarpfaceError(f"{capture.path}: the landmark fit needs at least 4 landmarks seen at the reference "
                                f"frame, found {seen}")
        tps = RBFSettings(kernel="thin_plate", affine=True, smoothing=0.0)
        m = fit_rbf(tl, ck[None], np.ones((1, len(tl)), bool), tps, mm_per_unit=capture.mm_per_unit)
        fitted = deform(np.asarray(template.points, np.float32), m, device=device).numpy()[0].astype(np.float64)
    else:
        fitted = fit_to_scan(template.points, tl, capture.scans[capture.reference], ck, device=device, seed=seed,
                             mm_per_unit=capture.mm_per_unit)
    fitted = conform(fitted, tri, capture.scans[capture.reference], device=device, rounds=16, smoothing=3,
                     min_reach=FIT_REACH_MM / capture.mm_per_unit)
    normals = trimesh.Trimesh(fitted, tri, process=False).vertex_normals
    # where the lips touch, the mesh says which lip each vertex belongs to: its surface paths (the lips meet only
    # at the corners), and where the landmarks cannot say, its normals (warpface.lips). A fit can fold one lip
    # over the other and flip its normals, so by normals alone the mesh would web across an open mouth
    labels = lip_labels(template.points, tri, template.landmarks[shared], np.asarray(template.ids)[shared]) \
        if s.lips == "mesh" else None
    return FittedTemplate(points=fitted, normals=normals, lips=labels, topology=template.topology, uvs=template.uvs)


def carry_template(tracker: Tracker, scan_result: TrackResult, fitted: FittedTemplate,
                   settings: TemplateSettings | None = None, *, report: Reporter | None = None) -> TrackResult:
    """The fitted template moved through every frame by the finished ``tracker``'s final deformation, then
    conformed to each frame's scan: a result with the template's vertices (T, V, 3), topology and UVs, and the
    scan result's key points, log and head motion.
    """
    s = settings or TemplateSettings()
    cap = tracker.capture
    points, error = tracker.carry(fitted.points, fitted.normals, fitted.lips)
    if s.conform_mm > 0:
        # the carried template closes its remaining gap to every frame's scan along the scan normals, smoothed
        # over the mesh (the per-point projection stops at 2 mm and cannot see the mesh); it moves no vertex along
        # the skin. Inner lips that the open mouth shows are where it matters
        tri = fitted.topology.triangles()
        with (report or Reporter(True)).bar(cap.frames - 1, "conforming the template") as bar:
            for t in range(cap.frames):
                if t == cap.reference:
                    continue
                Pt, dist = conform(points[t], tri, cap.scans[t], device=tracker.device,
                                   max_step=s.conform_mm / cap.mm_per_unit, return_distance=True)
                points[t] = Pt.astype(np.float32)
                error[t] = dist
                bar.update()
    return dataclasses.replace(scan_result, points=points, error=error, topology=fitted.topology, uvs=fitted.uvs)


def track_template(capture: Capture, template: FaceMesh, settings: TrackSettings | None = None,
                   template_settings: TemplateSettings | None = None, *,
                   quiet: bool = True) -> tuple[TrackResult, TrackResult]:
    """Track ``capture`` and carry the fitted ``template`` (in the capture's units) through it.

    Returns (template result: points (T, V, 3) with the template's topology and UVs, scan result).
    """
    s = settings or TrackSettings()
    report = Reporter(quiet)
    tracker = Tracker(capture, s, report=report)
    fitted = fit_template(capture, template, template_settings, device=tracker.device, seed=s.seed, report=report)
    scan_result = tracker.run()
    return carry_template(tracker, scan_result, fitted, template_settings, report=report), scan_result
