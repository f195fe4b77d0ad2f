"""Tracking: the reference frame's points follow the face through every frame (paper sections 4 and 5).

:class:`Tracker` holds what does not change during a run (the capture, its scan indices, the lip split and the
head motion) and :meth:`Tracker.run` reads as the method's stages: head motion, key-point low-pass, RBF fit and
deformation with its error field, then key-point insertion (candidates, registration, pruning) until the error
stops improving, then surface projection and, on scans with colours, the colour flow. Each evaluated key-point
set is an :class:`Estimate`.

Shapes: T frames, N reference points, M key points; positions in stage units, errors in stage units (the log in
mm).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from . import ibug, temporal
from .capture import Capture
from .device import copy_to_host, resolve_device
from .errors import WarpfaceError
from .geometry import Topology, UVSet, frame_sums, surface_spacing
from .insertion import (
    StillSurfaceTest,
    frame_points,
    inlier_mask,
    normal_part,
    prune,
    refine_candidates,
    select_candidates,
    tangential_rms,
)
from .kernels import nearest as _nk
from .keypoints import KeyPointSet
from .lips import LipSplit
from .nearest import FrameIndex, PointIndex, spatial_order
from .progress import Reporter
from .rbf import RBFModel, compose_rigid, deform, evaluate_numpy, fit_rbf, frames_of
from .rigid import SHARED_AFTER, head_motion, landmark_head_motion
from .settings import TrackSettings
from .surface_flow import colour_flow

__all__ = ["Tracker", "TrackResult", "TrackedKeypoints", "HeadMotion", "IterationRecord", "track"]

# a key point the registration placed in fewer than this share of the frames carries no motion
MIN_PLACED = 0.5
# a frame holds a deformation by its own key points when it has at least this many (or all of them); with fewer, its
# missing ones are interpolated from the frames beside it (KeyPointSet.fill_sparse_frames), and an untracked frame
# is filled from them (warpface.gaps)
MIN_FRAME_KEYPOINTS = 8
# another RBF than the one configured must predict the landmarks this much better (leave-one-out) to be chosen
SELECT_MARGIN = 0.05
# an insertion iteration is undone when the held-back landmarks' error rises by more than this share
HELD_TOLERANCE = 0.01
# the landmarks' registration is judged by cross-validation over this many interleaved folds of the landmarks, and
# kept only when it lowers the landmarks' mean squared miss by this share: the miss is mostly the deformation's own
# between landmarks, so a registration that changes nothing the landmarks can see is a coin toss, not a gain
CV_FOLDS = 4
CV_MARGIN = 0.02
# the final surface projection moves a point at most this far (mm) onto the scan's tangent plane: a point the
# deformation left a few mm off the skin (in the gap of an opening mouth, where the lips part faster than the key
# points follow) still belongs on the surface nearest it; farther off, the scan has a hole or an occlusion there
PROJECTION_MM = 5.0


@dataclass(frozen=True, eq=False)
class HeadMotion:
    """The rigid head motion x_t = R_t x_ref + t_t: rotation (T, 3, 3), translation (T, 3), float64."""

    rotation: np.ndarray
    translation: np.ndarray


@dataclass(frozen=True, eq=False)
class TrackedKeypoints:
    """The key points of a result: positions (T, M, 3) float32 (the fitted ones where used, the deformation's
    elsewhere), ids (M,) int64, origin (M strings, 'landmark' or 'added'), valid (T, M) bool (used in that
    frame's fit) and confidence (T, M) float32 (0 where not used; detected landmarks carry their lifting
    confidence).
    """

    positions: np.ndarray
    ids: np.ndarray
    origin: list
    valid: np.ndarray
    confidence: np.ndarray

    @property
    def count(self) -> int:
        """M."""
        return self.positions.shape[1]


@dataclass(frozen=True)
class IterationRecord:
    """One row of the convergence log: the error after a stage (mm, over the non-reference frames).

    iteration: 0 for the landmarks alone, then one per insertion iteration, then the surface projection and the
    colour flow. stage: None for the RBF stages, 'surface projection' and 'colour flow' for the last two.
    keypoints: M after it; added, removed: by it. seconds: its time. smoothing_frames: the median low-pass sigma of its new key points (of the landmarks in
    row 0). lip_split (row 0): whether the lip split was on. rejected: the error rose and the row was undone.
    sampled ... selected: candidate counts through sections 5.2-5.3. slid_mm: the new key points' registrations'
    rms shift along the skin; still_mm: the same registrations' onto the still reference scan (with sliding
    'auto'; the shift is kept when it is the larger). stage_seconds: candidates, refine and evaluate times.
    """

    iteration: int
    mean_mm: float
    rmse_mm: float
    keypoints: int
    added: int = 0
    removed: int = 0
    seconds: float = 0.0
    stage: str | None = None
    smoothing_frames: float | None = None
    lip_split: bool | None = None
    rejected: bool | None = None
    sampled: int | None = None
    above_threshold: int | None = None
    local_maxima: int | None = None
    temporal: int | None = None
    selected: int | None = None
    slid_mm: float | None = None
    still_mm: float | None = None
    stage_seconds: dict | None = None

    def to_dict(self) -> dict:
        """The row as a JSON-ready dict, without the fields that do not apply."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    @classmethod
    def from_dict(cls, d: dict) -> IterationRecord:
        """A row from :meth:`to_dict`'s form (unknown keys are ignored)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(eq=False)
class TrackResult:
    """The reference frame's points (or a template's vertices) followed through every frame.

    times (T,) float64; points (T, N, 3) float32 stage units, N in the reference frame's order; error (T, N)
    float32, distance to the nearest scan point of each frame, stage units; keypoints: the key points used;
    iterations: the convergence log; topology: the mesh's, or None for points; head: the rigid head motion or
    None; uvs: a template's texture coordinates or None; settings: what produced it; device; seconds; notes: what
    the tracker chose for this capture and why (one line each: the landmark scheme, the head motion, the RBF);
    tracked: (T,) bool, False at frames the capture could not track, whose sample was filled in (warpface.gaps),
    or None when every frame was tracked.
    """

    times: np.ndarray
    points: np.ndarray
    error: np.ndarray
    keypoints: TrackedKeypoints
    iterations: list
    topology: Topology | None
    settings: TrackSettings
    device: str
    seconds: float = 0.0
    head: HeadMotion | None = None
    uvs: UVSet | None = None
    notes: list = dataclasses.field(default_factory=list)
    tracked: np.ndarray | None = None

    def final_record(self) -> IterationRecord:
        """The last row of the log that was kept."""
        return next(r for r in reversed(self.iterations) if not r.rejected)


class Estimate:
    """One key-point set and what it gives: the RBF model, the deformed reference points (T, N, 3), their
    nearest-scan distance (T, N) and the error field (T, N) that drives insertion (the distance, or the
    point-to-plane error), with that error's mean and RMS in mm.

    When every frame is resident on the device the three stay there (``device_points`` (T, N) vec3,
    ``device_distance`` and ``device_error`` (T * N,) float) and ``points``, ``distance`` and ``error`` copy them
    to the host on first use: an insertion iteration needs only its picked points and each point's mean error, and
    a whole copy back is 0.1 GB for 150k points x 40 frames. Streaming, they are host arrays from the start.
    """

    def __init__(self, keypoints: KeyPointSet, model: RBFModel, mean_mm: float, rmse_mm: float, *,
                 points: np.ndarray | None = None, distance: np.ndarray | None = None,
                 error: np.ndarray | None = None, device_points: wp.array | None = None,
                 device_distance: wp.array | None = None, device_error: wp.array | None = None):
        self.keypoints, self.model, self.mean_mm, self.rmse_mm = keypoints, model, mean_mm, rmse_mm
        self._points, self._distance, self._error = points, distance, error
        self.device_points, self.device_distance, self.device_error = device_points, device_distance, device_error

    @property
    def shape(self) -> tuple[int, int]:
        """(T, N): frames and reference points."""
        return tuple(self.device_points.shape) if self._points is None else self._points.shape[:2]

    @property
    def points(self) -> np.ndarray:
        """(T, N, 3) float32 deformed reference points."""
        if self._points is None:
            self._points = copy_to_host(self.device_points, np.empty(self.shape + (3,), np.float32))
        return self._points

    @property
    def distance(self) -> np.ndarray:
        """(T, N) float32 distance of each to its frame's nearest scan point."""
        if self._distance is None:
            self._distance = copy_to_host(self.device_distance, np.empty(self.shape, np.float32))
        return self._distance

    @property
    def error(self) -> np.ndarray:
        """(T, N) float32 error field (the distance itself with the point metric)."""
        if self._error is None:
            self._error = self.distance if self.device_error is self.device_distance else \
                copy_to_host(self.device_error, np.empty(self.shape, np.float32))
        return self._error

    @property
    def deformed(self) -> np.ndarray | wp.array:
        """The deformed reference points where they are: (T, N) vec3 on the device, else (T, N, 3) on the host."""
        return self.points if self.device_points is None else self.device_points

    def on_host(self, points: np.ndarray, distance: np.ndarray) -> Estimate:
        """The same key points and model with new host points (T, N, 3) and distances (T, N) (the error field
        with them), nothing on the device.
        """
        return Estimate(self.keypoints, self.model, self.mean_mm, self.rmse_mm, points=points, distance=distance,
                        error=distance)


def _checked_colours(capture: Capture) -> list | None:
    """The capture's per-point colours, checked against its scans (one per point in every frame), or None."""
    if capture.colours is None:
        return None
    if len(capture.colours) != capture.frames:
        raise WarpfaceError(f"{capture.path}: {len(capture.colours)} frames of colours for {capture.frames} frames")
    for t, (c, sc) in enumerate(zip(capture.colours, capture.scans)):
        c = np.asarray(c)
        if c.shape != (len(sc),) or not np.isfinite(c).all():
            raise WarpfaceError(f"{capture.path}: colours at frame {t} have shape {c.shape}, expected ({len(sc)},) "
                                f"finite values, one per scan point")
    return capture.colours


class Tracker:
    """One capture's tracking run.

    capture: a :class:`warpface.Capture` with key points; settings: :class:`warpface.TrackSettings`. Building it
    indexes every frame's scan on the device; :meth:`run` tracks. After the run, :meth:`carry` moves other points
    of the reference surface (a fitted template) by the same final deformation.
    """

    def __init__(self, capture: Capture, settings: TrackSettings | None = None, *, report: Reporter | None = None):
        s = settings or TrackSettings()
        self.capture, self.settings = capture, s
        self.report = report or Reporter(True)
        self.device = resolve_device(s.device)
        if capture.keypoints is None:
            raise WarpfaceError(f"{capture.path}: no key points (detect them first: warpface.detect_keypoints)")
        self.T, self.ref, self.mmu = capture.frames, capture.reference, capture.mm_per_unit
        self.F0 = np.asarray(capture.scans[capture.reference], np.float32)
        self.N = len(self.F0)
        with self.report.bar(2, "indexing scans") as bar:
            # frames_per_chunk streams long captures: only one chunk of frames is on the device at a time
            self.scan_index = FrameIndex(capture.scans, device=self.device, frames_per_chunk=s.frames_per_chunk,
                                         colours=_checked_colours(capture))
            bar.update()
            self.ref_index = PointIndex(self.F0, device=self.device)
            bar.update()
        self.F0_wp = wp.array(self.F0, dtype=wp.vec3, device=self.device)
        self.others = np.array([t for t in range(self.T) if t != self.ref])
        self.use_head = s.head_motion.enabled and s.rbf.mode == "displacement"
        self.rbf = s.rbf
        self.degree = 2 if s.temporal.filter == "quadratic" else 0
        self.head = _identity_head(self.T)
        self.lips: LipSplit | None = None
        self.F0_lip = None
        self.final: Estimate | None = None
        self.notes: list[str] = []
        self._group_cache: dict = {}
        self._still: StillSurfaceTest | None = None

    # -- the run -------------------------------------------------------------------------------------------------

    def run(self) -> TrackResult:
        """Track the capture: the stages of the method, in order."""
        t_start = time.perf_counter()
        landmarks = self.initial_keypoints()
        self.split_lips(landmarks)
        # the head motion first (from the raw landmarks and the whole scans), then the landmarks' low-pass runs in
        # the head's frame, so a turning head does not lag behind; which head motion and which RBF, the landmarks'
        # own motion decides (leave-one-out), and whether optional landmarks (a detected chin) are used, the scans
        raw, sigma, landmarks, est = self.choose_deformation(landmarks)
        if self.settings.insertion.landmark_registration != 0.0 and len(self.others) and landmarks.count:
            est = self.register_landmarks(est, raw, sigma)
        log = [IterationRecord(iteration=0, mean_mm=round(est.mean_mm, 4), rmse_mm=round(est.rmse_mm, 4),
                               keypoints=landmarks.count, seconds=round(time.perf_counter() - t_start, 3),
                               lip_split=self.lips is not None, smoothing_frames=float(np.median(sigma)))]
        self.report.info(f"iteration 0: {landmarks.count} key points, mean {est.mean_mm:.3f} mm, "
                         f"rmse {est.rmse_mm:.3f} mm")
        est = self.insert_keypoints(est, landmarks, sigma, log)
        if self.settings.surface_projection:
            est = self.project_to_surface(est, log)
            if self.flows:
                est = self.flow_colours(est, log)
        self.final = est
        return self.result(est, landmarks, log, time.perf_counter() - t_start)

    def register_landmarks(self, est: Estimate, raw: KeyPointSet, sigma) -> Estimate:
        """Each landmark's position in every frame, blended with the registration of its reference patch into that
        frame (the GMM of section 5.4, started from the landmarks' deformation ``est``), then low-passed again;
        raw: the landmarks as given. With 'auto' each landmark's weight is the share of the two tracks' jitter
        (mean squared distance from their own low-pass) that is the given track's: a detector's noise leans on the
        scan, exact landmarks stay. Kept only where it lowers the scan error and, with 'auto', the landmarks'
        cross-validated miss by CV_MARGIN (``landmark_cv_error``): the scan error cannot see a patch that slides.
        """
        w = self.settings.insertion.landmark_registration
        kp = est.keypoints
        lm = np.flatnonzero(kp.is_landmark())
        _, idx = self.ref_index.nearest(kp.ref[lm])
        idx = idx.numpy()
        ins = self.settings.insertion
        pos, valid = refine_candidates(idx, self.ref_index, self.scan_index, est.deformed, self.ref, ins,
                                       self.settings.registration, ins.radius_mm / self.mmu)
        ok = valid & raw.valid[:, lm]
        ok[self.ref] = False                          # the reference frame defines the landmarks: it stays
        given = raw.frames[:, lm]
        # the patch is registered at the reference point nearest the landmark; the landmark keeps its offset
        registered = np.where(ok[..., None], pos + (kp.ref[lm] - self.F0[idx])[None], given)
        if w == "auto":
            # the given tracks' low-pass is the landmarks' deformation's own (est.keypoints)
            weight = self._registration_weights(raw, lm, given, kp.frames[:, lm], registered, ok, sigma)[None, :, None]
        else:
            weight = float(w)
        frames = raw.frames.copy()
        frames[:, lm] = np.where(ok[..., None], (1.0 - weight) * given + weight * registered, given)
        blended = self.lowpass(dataclasses.replace(raw, frames=frames), sigma)
        share = f"median weight {float(np.median(weight)):.2f}" if w == "auto" else f"weight {w:g}"
        cv = ""
        if w == "auto":
            # the cheap test first: it needs the RBF fits at the landmarks only, not the deformed scan points
            before, after = self.landmark_cv_error(est.keypoints, raw), self.landmark_cv_error(blended, raw)
            if after > before * (1.0 - CV_MARGIN):
                self.note(f"landmarks kept as given: with their patches' registration ({share}) the landmarks left "
                          f"out are missed by rms {np.sqrt(before):.3f} -> {np.sqrt(after):.3f} mm, not "
                          f"{CV_MARGIN:.0%} less in squares (the patches slide or add nothing)")
                return est
            cv = f", landmarks left out missed by rms {np.sqrt(before):.3f} -> {np.sqrt(after):.3f} mm"
        new = self.evaluate(blended)
        if new.mean_mm >= est.mean_mm:
            self.note(f"landmarks kept as given: their patches' registration ({share}) raised the scan error "
                      f"{est.mean_mm:.3f} -> {new.mean_mm:.3f} mm{cv}")
            return est
        self.note(f"landmarks blended with their patches' registration ({share}, {ok[self.others].mean():.0%} of "
                  f"the frames placed): scan error {est.mean_mm:.3f} -> {new.mean_mm:.3f} mm{cv}")
        return new

    def landmark_cv_error(self, kp: KeyPointSet, raw: KeyPointSet, folds: int = CV_FOLDS) -> float:
        """Mean squared distance (mm^2) from each landmark as given (raw, not low-passed) to where the deformation
        fitted to kp without it and its fold (every folds-th landmark in id order) puts it, over the non-reference
        frames where it was seen. The given positions' noise is independent of a deformation fitted without them,
        so it adds the same amount to every candidate's figure: the lower figure is the better deformation, as far
        as the landmarks can tell, tangential sliding included (which the scan error cannot see).
        """
        ids = np.sort(raw.ids[raw.is_landmark()])
        d = np.concatenate([self.held_misses(kp, raw, ids[f::folds]) for f in range(min(folds, len(ids)))])
        return float((d ** 2).sum(1).mean()) * self.mmu ** 2 if len(d) else 0.0

    def _smooth(self, raw: KeyPointSet, lm: np.ndarray, track: np.ndarray, sigma) -> np.ndarray:
        """The landmark tracks ``track`` (T, L, 3) low-passed as the landmarks are (in the head's frame)."""
        frames = raw.frames.copy()
        frames[:, lm] = track
        return self.lowpass(dataclasses.replace(raw, frames=frames), sigma).frames[:, lm]

    def _registration_weights(self, raw, lm, given, given_smooth, registered, ok, sigma) -> np.ndarray:
        """(L,) weights of the registered tracks: the given track's share of the two tracks' jitter (each one's
        mean squared distance from its own low-pass, over the frames where both are known). given_smooth: the
        given tracks (T, L, 3) low-passed.
        """
        def jitter(track, smooth):
            d2 = np.sum((track - smooth) ** 2, -1)
            return np.where(ok, d2, 0.0).sum(0) / np.maximum(ok.sum(0), 1)

        noise, slip = jitter(given, given_smooth), jitter(registered, self._smooth(raw, lm, registered, sigma))
        return noise / np.maximum(noise + slip, 1e-30)

    def initial_keypoints(self) -> KeyPointSet:
        """The capture's landmarks as a key-point set (those missing at the reference frame left out)."""
        cap = self.capture
        kp = KeyPointSet.from_landmarks(cap.keypoints, cap.keypoint_ids, cap.reference, ibug=cap.ibug_numbered)
        if kp.count == 0:
            raise WarpfaceError(f"{cap.path}: no usable key points at the reference frame")
        kp, sparse = kp.fill_sparse_frames(MIN_FRAME_KEYPOINTS)
        if sparse.any():
            at = ", ".join(f"{t:g}" for t in cap.times[sparse][:6]) + (" ..." if sparse.sum() > 6 else "")
            self.report.warn(f"{cap.path}: {int(sparse.sum())} frame(s) with fewer than {MIN_FRAME_KEYPOINTS} of "
                             f"the {kp.count} key points (time {at}): their missing key points are interpolated "
                             f"from the frames beside them")
        if not kp.ibug:
            why = "no ids" if not cap.keypoint_ids_authored else f"ids {int(kp.ids.min())}-{int(kp.ids.max())}"
            self.note(f"landmarks: {kp.count}, not numbered as iBUG's 68 ({why}): the generic path (no lip split, "
                      f"one kernel width, equal head-motion weights)")
        elif (marked := ibug.markers(kp.ids)).any():
            self.note(f"landmarks: {int((~marked).sum())} numbered as iBUG's and {int(marked.sum())} markers (ids "
                      f"from 68 up), tracked as plain landmarks")
        if self.scan_index.colours_np is not None and self.settings.registration.colour > 0:
            self.note(f"the scan's colours: key points placed by position and colour (--colour-weight "
                      f"{self.settings.registration.colour:g})")
        if self.flows:
            steps = self.settings.colour_flow.iterations
            self.note(f"the scan's colours: every point slid along the skin to its colour ({steps} steps of the "
                      f"colour flow)")
        return kp

    def note(self, line: str) -> None:
        """Record a choice the run made (TrackResult.notes) and say it."""
        self.notes.append(line)
        self.report.info(line)

    def split_lips(self, kp: KeyPointSet) -> None:
        """Let the lips part (RBFSettings.lip_split_mm), from the reference frame's inner-lip landmarks."""
        r = self.settings.rbf
        if r.lip_split_mm <= 0 or r.mode != "displacement" or not kp.ibug:
            return
        self.lips = LipSplit.from_keypoints(kp.ref, kp.ids, depth=r.lip_split_mm / self.mmu,
                                            reach=r.lip_reach_mm / self.mmu)
        if self.lips is None:
            self.report.info("lip split off: it needs the iBUG landmark ids 8, 27 and 60-67 at the reference frame")
        else:
            self.F0_lip = wp.array(self.lips.coordinate(self.F0).astype(np.float32), dtype=float, device=self.device)

    def choose_deformation(self, raw: KeyPointSet):
        """The landmarks, head motion and RBF settings of the run, among the candidates that
        ``landmark_candidates``, HeadMotionSettings.estimate and RBFSettings.select allow. For each head motion (with
        its own low-pass), the RBF whose deformation predicts each landmark's motion best from the others' (the mean
        leave-one-out error over the landmarks and frames); between head motions, the one whose deformed reference
        scan lies nearest every frame's scan (the landmarks cannot judge the skin far from them, which is what the
        head motion moves); between landmark sets the same, the optional landmarks kept only when their scan error
        is lower by SELECT_MARGIN. Sets them on the tracker; returns (the landmarks chosen, the low-pass sigma, the
        low-passed landmarks, their Estimate).
        """
        sets = self.landmark_candidates(raw)
        chosen, lines = None, []
        for sname, kp in sets:
            option = self._deformation_for(kp)
            lines.append((sname, option))
            # the first set (without the optional landmarks) wins unless another is clearly nearer the scans
            score = option[0] * (1.0 if chosen is None else 1.0 + SELECT_MARGIN)
            if chosen is None or score < chosen[0]:
                chosen = (score, sname, kp, option)
        _, sname, raw, (_, _, head, _, r, sigma, kp, est) = chosen
        self.use_head, self.head, self.rbf = head is not None, head or _identity_head(self.T), r
        if len(sets) > 1:
            errs = ", ".join(f"{n} {o[0]:.3f}" for n, o in lines)
            ids = ", ".join(str(int(i)) for i in self.capture.optional_keypoints)
            self.note(f"optional landmarks (ids {ids}, the detected chin): {sname} (landmark-only scan error mm: "
                      f"{errs}; used only when {SELECT_MARGIN:.0%} nearer the scans)")
        return raw, sigma, kp, est

    def _deformation_for(self, raw: KeyPointSet) -> tuple:
        """choose_deformation for one landmark set: (scan error mm, head motion's name, HeadMotion or None, RBF's
        name, RBFSettings, low-pass sigma, low-passed landmarks, Estimate).
        """
        heads = self.head_candidates(raw)
        rbfs = self.rbf_candidates()
        options, lines = [], []
        for hname, head in heads:
            self.use_head, self.head = head is not None, head or _identity_head(self.T)
            sigma = self.choose_lowpass(raw, say=len(heads) == 1)
            kp = self.lowpass(raw, sigma)
            best, scores = None, []
            for rname, r in rbfs if len(rbfs) > 1 else []:
                err = self.loo_error(kp, r)
                scores.append(f"{rname} {err:.3f}")
                # the settings as given win unless another candidate is clearly better (SELECT_MARGIN)
                score = err if rname == "as set" else err * (1.0 + SELECT_MARGIN)
                if best is None or score < best[0]:
                    best = (score, rname, r)
            rname, r = (best[1], best[2]) if best else rbfs[0]
            self.rbf = r
            est = self.evaluate(kp)
            options.append((est.mean_mm, hname, head, rname, r, sigma, kp, est))
            lines.append(f"head motion {hname}: RBF {rname}" + (f" (landmark leave-one-out mm: {', '.join(scores)})"
                                                                if scores else "") + f", scan error {est.mean_mm:.3f}")
        best = min(options, key=lambda o: o[0])
        if len(options) * len(rbfs) > 1:
            self.note(f"deformation: head motion {best[1]}, RBF {best[3]}; " + "; ".join(lines))
        return best

    def landmark_candidates(self, kp: KeyPointSet) -> list:
        """(name, KeyPointSet) pairs choose_deformation compares: the landmarks without the capture's optional ones
        (Capture.optional_keypoints: detected chin landmarks), then with them; the landmarks alone when it has none.
        """
        opt = self.capture.optional_keypoints
        drop = np.isin(kp.ids, np.asarray(opt if opt is not None else [], np.int64)) & kp.is_landmark()
        if not drop.any() or drop.all():
            return [("as given", kp)]
        return [("left out", kp.subset(~drop)), ("used", kp)]

    def head_candidates(self, kp: KeyPointSet) -> list:
        """(name, HeadMotion or None) pairs the run may use: as HeadMotionSettings says."""
        if not self.use_head:
            return [("off", None)]
        est = self.settings.head_motion.estimate
        out = []
        if est in ("auto", "scan"):
            out.append(("scan", self.scan_head_motion(kp)))
        if est in ("auto", "landmarks"):
            out.append(("landmarks", HeadMotion(*landmark_head_motion(kp.frames, kp.valid, self.ref))))
        if est == "auto":
            out.append(("off", None))
        return out

    def rbf_candidates(self) -> list:
        """(name, RBFSettings) pairs the landmarks choose among: the settings, and with RBFSettings.select 'auto' a
        thin-plate spline with an affine term (the landmark-only reference's own kind), exact and smoothed, in
        displacement mode. Narrower or wider Gaussians are not among them: the landmarks' leave-one-out error
        cannot see how far a kernel carries motion beyond them, which is where widths differ.
        """
        r = self.settings.rbf
        if r.select == "fixed" or r.mode != "displacement":
            return [("as set", r)]
        out = [("as set", r)]
        out += [("thin-plate + affine", dataclasses.replace(r, kernel="thin_plate", affine=True, smoothing=0.0)),
                ("thin-plate + affine, smoothed", dataclasses.replace(r, kernel="thin_plate", affine=True,
                                                                      smoothing=0.0, landmark_smoothing=1.0))]
        return out

    def loo_error(self, kp: KeyPointSet, r) -> float:
        """Mean leave-one-out error (mm) of the key points' deformation with RBF settings r, over the non-reference
        frames: each key point's target against the map fitted to the others.
        """
        _, e = self.fit(kp, r, leave_one_out=True)
        n = np.linalg.norm(e[self.others], axis=-1)
        return float(np.nanmean(n) * self.mmu)

    def scan_head_motion(self, kp: KeyPointSet) -> HeadMotion:
        """The per-frame rigid head motion from the whole scans (warpface.rigid.head_motion)."""
        hm = self.settings.head_motion
        reach = hm.reach_mm / self.mmu
        fade = hm.jaw_fade_mm / self.mmu
        jaw = self.jaw_plane(kp, fade) if reach > 0 and fade > 0 and not kp.has_contour() else None
        if reach > 0 and not kp.has_contour():
            if jaw is None:
                # without the jaw contour the open jaw is 'far from every landmark' too: the weights would fit it
                self.report.info("head motion: equal sample weights (weighting by the distance to the landmarks "
                                 "needs the jaw-contour landmarks, iBUG 0-16, or --head-motion-jaw-fade-mm)")
                reach = 0.0
            else:
                self.report.info("head motion: no jaw-contour landmarks; the skin below the lower lip is left out "
                                 "of the fit (it rides on the jaw)")
        with self.report.bar(1, "head motion") as bar:
            R, t = head_motion(self.scan_index, self.F0, self.ref, kp.frames, kp.valid, seed=self.settings.seed,
                               keypoint_reach=reach, shared_after=SHARED_AFTER if hm.shared else None,
                               jaw_plane=jaw)
            bar.update()
        return HeadMotion(R, t)

    def jaw_plane(self, kp: KeyPointSet, fade: float):
        """(origin (3,), up (3,), fade) for rigid.head_motion's jaw_plane: the reference frame's lower outer lip
        (iBUG 55-59), the unit direction from the mouth's landmarks to the brows', and the fade (stage units);
        None without iBUG numbering or those landmarks.
        """
        lm = ibug.numbered_as_ibug(kp.ids, kp.is_landmark()) if kp.ibug else None
        if lm is None:
            return None
        seen = lm & kp.valid[self.ref]
        ids = np.asarray(kp.ids)
        parts = [seen & np.isin(ids, sel) for sel in (ibug.LOWER_OUTER_LIP, ibug.MOUTH, ibug.BROWS)]
        if not all(p.any() for p in parts):
            return None
        lip, mouth, brows = (kp.ref[p].astype(np.float64).mean(0) for p in parts)
        up = brows - mouth
        norm = np.linalg.norm(up)
        if norm <= 0:
            return None
        return lip, up / norm, fade

    def _head(self):
        """(R, t) of the head motion, or (None, None) without one."""
        return (self.head.rotation, self.head.translation) if self.use_head else (None, None)

    def choose_lowpass(self, kp: KeyPointSet, say: bool = True):
        """The landmarks' low-pass sigma (frames): the setting, or with 'auto' one per landmark (or one for all)
        chosen by cross-validation of the trajectories in the head's frame.
        """
        ts = self.settings.temporal
        if ts.sigma_frames != "auto":
            return ts.sigma_frames
        # fast motion wants a narrow filter, slow motion and noisy detections a wide one: let the landmarks say,
        # each its own where neighbours > 0 (the motion differs across the face: a nose bridge stays still)
        local, times = kp.in_head(*self._head()), self.capture.times
        if ts.neighbours > 0:
            pick = temporal.choose_sigmas(local, times, self.degree, neighbours=ts.neighbours)
        else:
            pick = temporal.choose_sigma(local, times, self.degree)
        sigma = 1.5 if pick is None else pick
        msg = f"sigma {sigma:g} frames" if np.ndim(sigma) == 0 else \
            f"sigma {np.median(sigma):g} frames (per landmark {sigma.min():g}-{sigma.max():g})"
        if say:
            self.report.info(f"key-point low-pass: {msg}, chosen by cross-validation")
        return sigma

    def lowpass(self, kp: KeyPointSet, sigma, columns: np.ndarray | None = None) -> KeyPointSet:
        """Key-point trajectories low-passed in the head's frame (warpface.temporal)."""
        return temporal.lowpass_in_head(kp, *self._head(), sigma, self.capture.times, self.ref, columns=columns,
                                        degree=self.degree)

    def evaluate(self, kp: KeyPointSet) -> Estimate:
        """Section 4 and the error field: fit the RBFs to the key points, deform the reference points onto every
        frame and measure each one's distance to that frame's scan.
        """
        model = self.fit(kp)
        plane = self.settings.insertion.error_metric == "plane"
        streaming = self.scan_index.streaming
        if streaming:
            P = np.empty((self.T, self.N, 3), np.float32)
            d = np.empty((self.T, self.N), np.float32)
            e = d if not plane else np.empty((self.T, self.N), np.float32)
        sums = np.empty((self.T, 2))
        for a, b in self.scan_index.ranges():
            idx_c = self.scan_index.index(a)
            Pc = deform(self.F0_wp, frames_of(model, a, b), device=self.device, point_lip=self.F0_lip)
            flat = Pc.flatten()
            dist, idx = idx_c.nearest(flat, self._groups(b - a, self.N), order=self._order(b - a, self.F0))
            err = idx_c.point_to_plane(flat, idx, self.scan_index.chunk_normals(a)) if plane else dist
            sums[a:b] = frame_sums(err, b - a)
            if streaming:
                copy_to_host(dist, d[a:b])
                if plane:
                    copy_to_host(err, e[a:b])
                copy_to_host(Pc, P[a:b])
        mean, rmse = self.stats(sums)
        if streaming:
            return Estimate(kp, model, mean, rmse, points=P, distance=d, error=e)
        # every frame resident: one range, its arrays stay on the device until the host asks for them
        return Estimate(kp, model, mean, rmse, device_points=Pc, device_distance=dist, device_error=err)

    def fit(self, kp: KeyPointSet, r=None, leave_one_out: bool = False):
        """The per-frame RBF maps of section 4 through the key points (RBF settings r, default the run's); in
        displacement mode with head motion, fitted to the expression in the head's frame and composed with the
        rigid motion. With leave_one_out: (maps, the (T, M, 3) leave-one-out residuals in the head's frame).
        """
        r = r or self.rbf
        smoothing = r.landmark_smoothing * kp.is_landmark().astype(np.float64) if r.landmark_smoothing > 0 else None
        # anatomical widths (jaw contour, brows) in displacement mode; the paper's variant has one width
        widths = kp.width_scale(r.contour_width, r.brow_width) if r.mode == "displacement" else None
        frames = kp.frames
        if self.use_head:
            R, t = self.head.rotation, self.head.translation
            frames = np.einsum("tji,tmj->tmi", R, kp.frames - t[:, None])          # R^T (K - t)
        out = fit_rbf(kp.ref, frames, kp.valid, r, mm_per_unit=self.mmu, frame_labels=self.capture.times,
                      src_lip=self.lip_coordinate(kp.ref), point_smoothing=smoothing, width_scale=widths,
                      leave_one_out=leave_one_out)
        if leave_one_out:
            return out
        return compose_rigid(out, self.head.rotation, self.head.translation) if self.use_head else out

    def insert_keypoints(self, est: Estimate, landmarks: KeyPointSet, sigma, log: list) -> Estimate:
        """Section 5: add key points where the error is high, until the mean error improves by less than the
        tolerance, stops falling, or no candidate is left.
        """
        ins = self.settings.insertion
        rng = np.random.default_rng(self.settings.seed)
        eligible = inlier_mask(self.ref_index, surface_spacing(self.F0)) if ins.iterations else None
        held = self.held_landmarks(landmarks)
        held_mm = self.held_error(est.keypoints, landmarks, held)
        with self.report.bar(ins.iterations, "inserting key points") as bar:
            for it in range(1, ins.iterations + 1):
                step = self.insertion_step(it, est, landmarks, sigma, eligible, rng)
                if step is None:
                    break
                new, row = step
                improvement = (est.mean_mm - new.mean_mm) / max(est.mean_mm, 1e-12)
                if new.mean_mm >= est.mean_mm:
                    log.append(dataclasses.replace(row, rejected=True))
                    self.report.info(f"iteration {it}: error rose to {new.mean_mm:.3f} mm; keeping the previous "
                                     f"key points")
                    break
                new_held = self.held_error(new.keypoints, landmarks, held)
                if new_held > held_mm * (1.0 + HELD_TOLERANCE):
                    # the new key points pull the deformation away from landmarks it was not fitted to: their
                    # registrations slid, and the nearest-point error cannot see it
                    log.append(dataclasses.replace(row, rejected=True))
                    self.report.info(f"iteration {it}: the held-back landmarks' error rose ({held_mm:.3f} -> "
                                     f"{new_held:.3f} mm); keeping the previous key points")
                    break
                held_mm = new_held
                est = new
                log.append(row)
                self.report.info(f"iteration {it}: +{row.added} -{row.removed} -> {row.keypoints} key points, mean "
                                 f"{est.mean_mm:.3f} mm, rmse {est.rmse_mm:.3f} mm ({row.seconds:.1f} s)")
                bar.update()
                if improvement < ins.tolerance:
                    break
        return est

    def held_landmarks(self, landmarks: KeyPointSet) -> np.ndarray:
        """The ids (H,) of the landmarks that judge each insertion iteration (InsertionSettings.holdout of them,
        spread over the face: every k-th in id order); empty when off or with too few landmarks.
        """
        share = self.settings.insertion.holdout
        ids = np.sort(landmarks.ids[landmarks.is_landmark()])
        if share <= 0 or len(ids) < 12:
            return np.zeros(0, np.int64)
        return ids[:: max(int(round(1.0 / share)), 2)]

    def held_error(self, kp: KeyPointSet, landmarks: KeyPointSet, held: np.ndarray) -> float:
        """Mean distance (mm) from the held-back landmarks to where the deformation fitted without them puts them,
        over the non-reference frames where they were seen (0 with none held back).
        """
        if len(held) == 0:
            return 0.0
        d = np.linalg.norm(self.held_misses(kp, landmarks, held), axis=1)
        return float(d.mean() * self.mmu) if len(d) else 0.0

    def held_misses(self, kp: KeyPointSet, landmarks: KeyPointSet, held: np.ndarray) -> np.ndarray:
        """(n, 3) stage units: where the deformation fitted to kp without the landmarks ``held`` (ids) puts each of
        them, less its position in ``landmarks``, for every non-reference frame where it was seen.
        """
        model = self.fit(kp.subset(~(np.isin(kp.ids, held) & kp.is_landmark())))
        h = np.flatnonzero(np.isin(landmarks.ids, held) & landmarks.is_landmark())
        ref = landmarks.ref[h]
        lip = self.lip_coordinate(ref)
        d = [(evaluate_numpy(model, ref, t, point_lip=lip) - landmarks.frames[t, h])[landmarks.valid[t, h]]
             for t in self.others]
        return np.concatenate(d) if d else np.zeros((0, 3))

    def insertion_step(self, it: int, est: Estimate, landmarks: KeyPointSet, sigma, eligible, rng):
        """One iteration of section 5: candidates (5.2-5.3), their registration in every frame (5.4), the new key
        points' low-pass, pruning (5.5) and the new estimate. None when nothing could be added.
        """
        ins = self.settings.insertion
        radius = ins.radius_mm / self.mmu
        t0 = time.perf_counter()
        kp = est.keypoints
        near_kp = np.zeros(self.N, bool)          # points already at a key point cannot become one again
        if kp.count:
            _, kidx = self.ref_index.nearest(kp.ref)
            near_kp[kidx.numpy()] = True
        picked, info = select_candidates(self.ref_index, est.error if est.device_error is None else est.device_error,
                                         eligible & ~near_kp, self.ref, ins, radius, rng)
        t_cand = time.perf_counter()
        if len(picked) == 0:
            self.report.info(f"iteration {it}: no candidates left; stopping")
            return None
        pos, valid = refine_candidates(picked, self.ref_index, self.scan_index, est.deformed, self.ref, ins,
                                       self.settings.registration, radius)
        info.update(self.keep_sliding(picked, pos, valid, est.deformed, radius))
        t_ref = time.perf_counter()
        placed = valid[self.others].mean(0) >= MIN_PLACED if len(self.others) else np.ones(len(picked), bool)
        picked, pos, valid = picked[placed], pos[:, placed], valid[:, placed]
        if len(picked) == 0:
            self.report.info(f"iteration {it}: no candidate could be registered; stopping")
            return None
        new = kp.extend(self.F0[picked].astype(np.float64), pos, valid)
        is_added = np.arange(new.count) >= kp.count
        added_sigma = self.added_sigma(new, is_added, sigma, landmarks)
        new = self.lowpass(new, added_sigma, columns=is_added)
        removed = 0
        if ins.prune:
            new, removed = prune(new, kp.count, self.keypoint_error(new), keep_landmarks=ins.keep_landmarks)
        t_eval = time.perf_counter()
        out = self.evaluate(new)
        t_end = time.perf_counter()
        # where the iteration's time went (evaluate: RBF fit, deformation, nearest-point error)
        info["stage_seconds"] = dict(candidates=round(t_cand - t0, 3), refine=round(t_ref - t_cand, 3),
                                     evaluate=round(t_end - t_eval, 3))
        med = np.median(np.asarray(added_sigma)[is_added] if np.ndim(added_sigma) else added_sigma)
        row = IterationRecord(iteration=it, mean_mm=round(out.mean_mm, 4), rmse_mm=round(out.rmse_mm, 4),
                              keypoints=new.count, added=int(len(picked)), removed=removed,
                              seconds=round(time.perf_counter() - t0, 3), smoothing_frames=float(med), **info)
        return out, row

    def keep_sliding(self, picked: np.ndarray, pos: np.ndarray, valid: np.ndarray, deformed, radius: float) -> dict:
        """InsertionSettings.sliding: where it says so, keep only the part of each registration's shift along the
        scan's normal (pos (T, K, 3) is changed in place), the rest being sliding along the skin that the
        registration makes up. Returns the log's figures: the registrations' rms tangential shift and, with
        'auto', the rms slide of the same patches on the still reference scan (``StillSurfaceTest``), in mm.
        """
        mode = self.settings.insertion.sliding
        if mode == "full" or len(self.others) == 0:
            return {}
        start = frame_points(deformed, self.others, picked).astype(np.float64)
        _, idx = self.scan_index.nearest(pos[self.others].reshape(-1, 3), np.repeat(self.others, len(picked)))
        normals = self.scan_index.normals_np()[idx].reshape(start.shape).astype(np.float64)
        shift = pos[self.others] - start
        slid = tangential_rms(shift, normals, valid[self.others])
        out = {"slid_mm": round(float(slid * self.mmu), 4)}
        if mode == "auto":
            if self._still is None:
                rs = self.settings.registration
                colours = self.scan_index.colours_np
                ref_colours = None if colours is None or rs.colour <= 0 else \
                    colours[self.scan_index.offsets[self.ref]:self.scan_index.offsets[self.ref + 1]]
                self._still = StillSurfaceTest(self.F0, device=self.device, colours=ref_colours)
            still = self._still.slide(self.F0[picked], self.settings.insertion, self.settings.registration, radius)
            out["still_mm"] = round(float(still * self.mmu), 4)
            if slid > still:
                return out
        # the normal part alone: the key point moves to the scan along the normal, and stays where the
        # deformation put it along the skin
        pos[self.others] = start + normal_part(shift, normals)
        return out

    def added_sigma(self, new: KeyPointSet, is_added: np.ndarray, sigma, landmarks: KeyPointSet):
        """The low-pass sigma of the key points just added (is_added (M,)): the setting, else each one's nearest
        landmark's; with 'auto', the new key points' own cross-validated one where that is larger (noisier
        registrations on sparse scans: cross-validation undersmooths errors correlated over time, as
        registration lag is).
        """
        ts = self.settings.temporal
        if ts.added_sigma_frames is not None:
            return ts.added_sigma_frames
        if ts.sigma_frames != "auto":
            return sigma
        own = temporal.choose_sigma(new.in_head(*self._head()), self.capture.times, self.degree, columns=is_added)
        if np.ndim(sigma):
            near = ((new.ref[:, None] - landmarks.ref[None]) ** 2).sum(-1).argmin(1)
            return np.where(is_added, np.maximum(sigma[near], own or 0.0), 0.0)
        return max(sigma, own) if own is not None else sigma

    def project_to_surface(self, est: Estimate, log: list) -> Estimate:
        """Move each tracked point along the scan normal onto the scan's surface (at most PROJECTION_MM): removes
        the off-surface residual the key-point RBF leaves between key points. The plane is the one fitted to the
        nearest scan point's neighbours (``projection_plane`` fitted), whose offset from that point is its sensor
        noise, or the point's own tangent plane (nearest).
        """
        t0 = time.perf_counter()
        P, dist, sums = self.project(est.deformed)
        mean, rmse = self.stats(sums)
        log.append(IterationRecord(iteration=log[-1].iteration + 1, stage="surface projection",
                                   mean_mm=round(mean, 4), rmse_mm=round(rmse, 4), keypoints=est.keypoints.count,
                                   seconds=round(time.perf_counter() - t0, 3)))
        return est.on_host(P, dist)

    @property
    def flows(self) -> bool:
        """Whether the run ends with the colour flow: the scans carry colours, the flow has steps, and the final
        snap is on (each step ends with it).
        """
        return (self.scan_index.colours_np is not None and self.settings.colour_flow.iterations > 0
                and self.settings.surface_projection)

    def flow_colours(self, est: Estimate, log: list) -> Estimate:
        """Slide each tracked point along the scan until its colour matches the reference frame's
        (warpface.surface_flow): the tangential sliding between key points that the geometry cannot see.
        """
        t0 = time.perf_counter()
        P, dist, sums = self.flow(np.asarray(est.points, np.float32), self.F0)
        mean, rmse = self.stats(sums)
        log.append(IterationRecord(iteration=log[-1].iteration + 1, stage="colour flow",
                                   mean_mm=round(mean, 4), rmse_mm=round(rmse, 4), keypoints=est.keypoints.count,
                                   seconds=round(time.perf_counter() - t0, 3)))
        return est.on_host(P, dist)

    def flow(self, P: np.ndarray, reference: np.ndarray):
        """The colour flow of tracked points (T, n, 3) whose reference-frame positions are (n, 3); returns
        ``project``'s triple for the final positions.
        """
        return colour_flow(P, reference, self.scan_index, self.ref, self.settings.colour_flow, self.mmu,
                           self.project, self.report)

    def result(self, est: Estimate, landmarks: KeyPointSet, log: list, seconds: float) -> TrackResult:
        """The result record: points, error, every key point (landmarks pruned on the way stay in, marked unused,
        so transfer finds their ids), the log and the head motion.
        """
        kp = est.keypoints
        gone = ~np.isin(landmarks.ids, kp.ids)
        if gone.any():
            kp = dataclasses.replace(kp, ref=np.concatenate([kp.ref, landmarks.ref[gone]]),
                                     frames=np.concatenate([kp.frames, landmarks.frames[:, gone]], axis=1),
                                     valid=np.concatenate([kp.valid, np.zeros((self.T, int(gone.sum())), bool)], axis=1),
                                     ids=np.concatenate([kp.ids, landmarks.ids[gone]]),
                                     origin=kp.origin + ["landmark"] * int(gone.sum()))
        # positions of every key point in every frame: the fitted ones where valid, the deformation elsewhere
        k_lip = self.lip_coordinate(kp.ref)
        Kdef = np.stack([evaluate_numpy(est.model, kp.ref, t, point_lip=k_lip) for t in range(self.T)])
        kpos = np.where(kp.valid[..., None], kp.frames, Kdef).astype(np.float32)
        conf = kp.valid.astype(np.float32)
        cap = self.capture
        if cap.keypoint_confidence is not None:
            col = {int(i): c for c, i in enumerate(cap.keypoint_ids)}
            for m, (i, o) in enumerate(zip(kp.ids, kp.origin)):
                if o == "landmark" and int(i) in col:
                    conf[:, m] *= np.asarray(cap.keypoint_confidence, np.float32)[:, col[int(i)]]
        return TrackResult(times=cap.times, points=np.asarray(est.points, np.float32),
                           error=np.asarray(est.distance, np.float32),
                           keypoints=TrackedKeypoints(kpos, kp.ids, list(kp.origin), kp.valid, conf),
                           iterations=log, topology=cap.topology, settings=self.settings, device=self.device,
                           seconds=seconds, head=self.head if self.use_head else None, notes=list(self.notes))

    # -- helpers the stages share ---------------------------------------------------------------------------------

    def lip_coordinate(self, points: np.ndarray, normals: np.ndarray | None = None,
                       labels: np.ndarray | None = None):
        """(n,) lip coordinates of reference-frame points (n, 3) with optional normals (n, 3) and lip labels (n,)
        (warpface.lips), or None without a lip split.
        """
        return None if self.lips is None else self.lips.coordinate(points, normals, labels)

    def _groups(self, frames: int, n: int) -> wp.array:
        """The frame (0..frames-1 within a chunk) of each of frames x n flattened queries, made once per shape."""
        key = (frames, n)
        if key not in self._group_cache:
            self._group_cache[key] = wp.array(np.repeat(np.arange(frames, dtype=np.int32), n), dtype=wp.int32,
                                              device=self.device)
        return self._group_cache[key]

    def _order(self, frames: int, points: np.ndarray) -> wp.array:
        """The order (frames x n,) of frames x n flattened queries that follow reference points (n, 3) into each
        frame: frame by frame, the points in spatial order (warpface.nearest.spatial_order), made once per shape.
        The deformation keeps neighbours together, so the reference frame's order serves every frame.
        """
        key = ("order", frames, len(points))
        if key not in self._group_cache:
            self._group_cache[key] = wp.array(spatial_order(points, self.scan_index.cell, frames=frames),
                                              dtype=wp.int32, device=self.device)
        return self._group_cache[key]

    def project(self, P: np.ndarray, reference: np.ndarray | None = None, *, measure: bool = True):
        """Snap tracked points (T, n, 3) onto the scan's planes (``project_to_surface``); returns them, the new
        nearest distance (T, n) and its per-frame sums (T, 2) (see ``stats``).

        P: a host array, or a Warp array (T, n) vec3 of every frame on the device (resident scans);
        reference: the points' reference-frame positions (n, 3), kept exactly (default: the reference scan);
        measure: False leaves the distances out (None, None in their place), for a snap whose distances no one reads.
        """
        T, n = P.shape[:2]
        Pn = np.empty((T, n, 3), np.float32)
        d = np.empty((self.T, n), np.float32)
        sums = np.empty((self.T, 2))
        on_device = isinstance(P, wp.array)
        if reference is None:
            at_ref = P[self.ref].numpy() if on_device else P[self.ref]
        for a, b in self.scan_index.ranges():
            idx_c = self.scan_index.index(a)
            groups = self._groups(b - a, n)
            order = self._order(b - a, at_ref if reference is None else reference)
            flat = P.flatten() if on_device else \
                wp.array(np.ascontiguousarray(P[a:b].reshape(-1, 3), np.float32), dtype=wp.vec3, device=self.device)
            _, idx = idx_c.nearest(flat, groups, order=order)
            out = wp.empty_like(flat)
            offsets = (self.scan_index.chunk_plane_offsets(a) if self.settings.projection_plane == "fitted"
                       else wp.empty(0, dtype=float, device=self.device))
            wp.launch(_nk.project_to_plane, dim=flat.shape[0],
                      inputs=[flat, idx, idx_c.points, self.scan_index.chunk_normals(a), offsets,
                              float(PROJECTION_MM / self.mmu)], outputs=[out], device=self.device)
            copy_to_host(out, Pn[a:b])
            if measure:
                dd, _ = idx_c.nearest(out, groups, order=order)
                copy_to_host(dd, d[a:b])
                sums[a:b] = frame_sums(dd, b - a)
        Pn[self.ref] = self.F0 if reference is None else reference
        if not measure:
            return Pn, None, None
        d[self.ref] = 0.0
        return Pn, d, sums

    def distance(self, P: np.ndarray) -> np.ndarray:
        """(T, n) distance from points (T, n, 3) to the nearest scan point of their frame."""
        T, n, _ = P.shape
        return self.scan_index.nearest(P.reshape(-1, 3), np.repeat(np.arange(T), n))[0].reshape(T, n)

    def stats(self, sums: np.ndarray) -> tuple[float, float]:
        """Mean and RMS (mm) of an error field over the non-reference frames, from its per-frame sums and sums of
        squares (T, 2) (warpface.geometry.frame_sums) over the N points of each frame.
        """
        s = sums[self.others].sum(0) / max(len(self.others) * self.N, 1)
        return float(s[0] * self.mmu), float(np.sqrt(s[1]) * self.mmu)

    def keypoint_error(self, kp: KeyPointSet) -> np.ndarray:
        """(M,) mean distance from each key point's frame positions to that frame's scan, over valid frames."""
        pos = np.where(np.isfinite(kp.frames), kp.frames, 0.0)
        d = self.distance(pos)
        v = kp.valid.copy()
        v[self.ref] = False
        return np.where(v, d, 0.0).sum(0) / np.maximum(v.sum(0), 1)

    def carry(self, points: np.ndarray, normals: np.ndarray | None = None, labels: np.ndarray | None = None):
        """Move other points of the reference surface (V, 3) (a fitted template) by the run's final deformation
        and, when on, its surface projection and colour flow. normals (V, 3) and lip labels (V,) pick each one's lip where the
        lips touch (warpface.lips). Returns positions (T, V, 3) float32 (exact at the reference frame) and their
        distance to each frame's scan (T, V) float32.
        """
        if self.final is None:
            raise RuntimeError("Tracker.carry needs a finished run()")
        C = np.ascontiguousarray(points, np.float32).reshape(-1, 3)
        Cw = wp.array(C, dtype=wp.vec3, device=self.device)
        c_lip = self.lip_coordinate(C, normals, labels)
        model = self.final.model
        Pc = np.concatenate([deform(Cw, frames_of(model, a, b), device=self.device, point_lip=c_lip).numpy()
                             for a, b in self.scan_index.ranges()])
        if self.settings.surface_projection:
            Pc, err, _ = self.project(Pc, reference=C)
            if self.flows:
                Pc, err, _ = self.flow(Pc, C)
        else:
            err = self.distance(Pc)
        Pc[self.ref] = C
        return Pc.astype(np.float32), err.astype(np.float32)


def _identity_head(T: int) -> HeadMotion:
    return HeadMotion(np.tile(np.eye(3), (T, 1, 1)), np.zeros((T, 3)))


def track(capture: Capture, settings: TrackSettings | None = None, *, quiet: bool = True) -> TrackResult:
    """Track ``capture``: deform its reference frame onto every frame with key-point RBFs, inserting key points
    where the error is high (paper section 5) until it stops improving.

    A capture with cameras and images but no key points gets them detected first, with default
    :class:`warpface.LandmarkSettings`. Returns a :class:`TrackResult` with points (T, N, 3) and error (T, N) in
    stage units.
    """
    report = Reporter(quiet)
    if capture.keypoints is None:
        from .detection import ensure_keypoints
        capture, _ = ensure_keypoints(capture, device=resolve_device((settings or TrackSettings()).device),
                                      report=report)
    return Tracker(capture, settings, report=report).run()
