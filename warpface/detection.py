"""Key points from images: detect 2-D landmarks in every camera's image, optionally stabilise them over time with
optical flow (warpface.flow), and lift them onto each frame's scan (warpface.lift); paper sections 3 and 5.1.

Shapes: T frames, V views, L = 68 iBUG landmarks. Pixels (x right, y down); 3-D points in stage units.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from . import ibug
from .calibration import apply_calibration, load_calibration
from .capture import Capture
from .detectors import Detector, make_detector
from .errors import WarpfaceError
from .flow import refine_with_flow
from .lift import lift_landmarks
from .progress import Reporter
from .settings import LandmarkSettings

__all__ = ["LandmarkReport", "detect_keypoints", "ensure_keypoints", "despike"]


@dataclass
class LandmarkReport:
    """What detection found. pixels (V, T, L, 2) NaN where not detected; detected (V, T) bool;
    jitter_px: RMS frame-to-frame second difference of the 2-D tracks before and after flow refinement (the same
    twice without it); jitter_mm: the same for the lifted 3-D trajectories; warnings: one line per problem frame;
    flow: whether the tracks were refined with optical flow.
    """

    pixels: np.ndarray
    detected: np.ndarray
    confidence: np.ndarray
    jitter_px: tuple
    jitter_mm: float
    warnings: list
    flow: bool = False

    def summary(self) -> str:
        """One line: faces found, 2-D and 3-D jitter."""
        V, T = self.detected.shape
        jitter = (f"{self.jitter_px[0]:.2f} px -> {self.jitter_px[1]:.2f} px with flow" if self.flow
                  else f"{self.jitter_px[0]:.2f} px")
        return (f"landmarks: a face in {int(self.detected.sum())} of {V * T} images ({V} views x {T} frames); "
                f"2-D jitter {jitter}; 3-D jitter {self.jitter_mm:.2f} mm")


def _jitter(tracks: np.ndarray) -> float:
    """RMS second difference over time of tracks (..., T, L, D), ignoring NaNs."""
    if tracks.shape[-3] < 3:
        return 0.0
    a = tracks[..., 2:, :, :] - 2 * tracks[..., 1:-1, :, :] + tracks[..., :-2, :, :]
    n = np.linalg.norm(a, axis=-1)
    n = n[np.isfinite(n)]
    return float(np.sqrt((n ** 2).mean())) if len(n) else 0.0


def despike(tracks: np.ndarray, threshold: float) -> np.ndarray:
    """(T, L) bool: spikes in 3-D tracks (T, L, 3).

    Each sample is compared with what its neighbours predict without it: the mean of the two either side, and the
    linear extrapolations from the two before and the two after. Its residual is the smallest of those misses, so
    one bad neighbour cannot make a good sample look bad, and a spike is far from every prediction. Smooth motion,
    even fast, leaves residuals of about the frame-to-frame acceleration. NaN samples are never spikes; T < 5 finds
    none.
    """
    T = len(tracks)
    out = np.zeros(tracks.shape[:2], bool)
    if T < 5:
        return out      # too short to tell a spike from the motion
    x = np.asarray(tracks, np.float64)
    nan = np.full_like(x[:1], np.nan)
    prev1, prev2 = np.concatenate([nan, x[:-1]]), np.concatenate([nan, nan, x[:-2]])
    next1, next2 = np.concatenate([x[1:], nan]), np.concatenate([x[2:], nan, nan])
    preds = np.stack([0.5 * (prev1 + next1), 2 * prev1 - prev2, 2 * next1 - next2])
    r = np.linalg.norm(x[None] - preds, axis=-1)
    with np.errstate(invalid="ignore"):
        r = np.where(np.isfinite(r), r, np.inf).min(0)
    return np.isfinite(r) & (r > threshold) & np.isfinite(x).all(-1)


def detect_keypoints(capture: Capture, settings: LandmarkSettings | None = None, *, device: str = "cpu",
                     detector: Detector | None = None, report: Reporter | None = None
                     ) -> tuple[Capture, LandmarkReport]:
    """A copy of ``capture`` whose key points (T, 68, 3) are detected in the images of ``capture.views``, and
    what detection found. ``capture`` itself is not changed.

    A frame whose image is missing, or where no face is found, is reported in the warnings (the report's and the
    new capture's) and its landmarks are missing (NaN) in that view; the run goes on.
    """
    s = settings or LandmarkSettings()
    views = capture.views or []
    if not views:
        raise WarpfaceError(f"{capture.path}: the capture has no cameras with images to detect key points in")
    # a calibration file that cannot be read fails before the detection, not after it
    offsets = load_calibration(s.calibration) if s.calibration is not None else None
    own = detector is None
    det = detector or make_detector(s.backend)
    rep = report or Reporter(quiet=True)
    try:
        pixels, conf, detected, images, warnings = _detect_images(capture, views, det, rep)
    finally:
        if own:
            det.close()
    refined, kp, kconf = _lift(capture, s, views, pixels, images, conf, detected, offsets, device, rep)
    out = dataclasses.replace(capture, keypoints=kp, keypoint_ids=np.arange(ibug.COUNT, dtype=np.int64),
                              keypoint_names=list(ibug.NAMES), keypoint_confidence=kconf,
                              keypoints_prim=f"(detected: {det.name})", optional_keypoints=_optional(s),
                              warnings=list(capture.warnings) + warnings)
    out.check_keypoints(ignore=_left_out(s))
    return out, LandmarkReport(pixels=refined, detected=detected, confidence=kconf,
                               jitter_px=(_jitter(pixels), _jitter(refined)),
                               jitter_mm=_jitter(kp.astype(np.float64)) * capture.mm_per_unit, warnings=warnings,
                               flow=bool(s.optical_flow))


def ensure_keypoints(capture: Capture, settings: LandmarkSettings | None = None, *, device: str,
                     report: Reporter | None = None, force: bool = False) -> tuple[Capture, LandmarkReport | None]:
    """The capture with key points: itself when it has them (and ``force`` is off), else detected in its images,
    or, with ``settings.scan_views`` > 0, in renders of its own scan (warpface.scanviews). Returns (capture, the
    detection's report or None).
    """
    s = settings or LandmarkSettings()
    if capture.keypoints is not None and not force:
        return capture, None
    rep = report or Reporter(quiet=True)
    det = None
    try:
        if s.scan_views > 0:
            from .scanviews import scan_views
            colours = capture.colours is not None
            if colours:
                det = make_detector(s.backend)
                colours = _colour_renders_serve(capture, s, det, device, rep)
            with rep.bar(1, "rendering the scan") as bar:
                capture = dataclasses.replace(capture, views=scan_views(capture, cameras=s.scan_views,
                                                                        forward=s.face_forward, device=device,
                                                                        colours=colours))
                bar.update()
        if not capture.views:
            raise WarpfaceError(f"{capture.path}: the capture has no key points and no cameras with images "
                                f"(--scan-views N detects them in renders of the scan)")
        return detect_keypoints(capture, s, device=device, detector=det, report=rep)
    finally:
        if det is not None:
            det.close()


def _colour_renders_serve(capture: Capture, s: LandmarkSettings, det: Detector, device: str, rep: Reporter) -> bool:
    """Whether the scan's colours go into its renders: the reference frame is rendered both ways and the detector
    run on each; the colours serve unless the detector finds the face in fewer of their views than in the grey
    ones (colours that are not skin, a pattern or a false-colour map, can hide the face that the shape shows).
    """
    from .scanviews import scan_views
    ref = capture.reference
    found = {}
    for colours in (True, False):
        views = scan_views(capture, cameras=s.scan_views, forward=s.face_forward, device=device, colours=colours,
                           frames=[ref])
        found[colours] = sum(det.detect(v.image(ref), _scan_centre(capture, v, ref)) is not None for v in views)
    if found[True] < found[False]:
        rep.warn(f"{capture.path}: the scan rendered in its colours shows the face in {found[True]} of "
                 f"{s.scan_views} views at the reference frame, in grey in {found[False]}: detecting in grey renders")
        return False
    return True


def _detect_images(capture, views, det, rep):
    """Every view's 2-D landmarks in every frame: pixels (V, T, L, 2) NaN where not found, confidence (V, T, L),
    detected (V, T) bool, the images (V lists of T), and one warning per missing image or face.
    """
    T, V, L = capture.frames, len(views), ibug.COUNT
    pixels = np.full((V, T, L, 2), np.nan)
    conf = np.zeros((V, T, L))
    detected = np.zeros((V, T), bool)
    warnings: list[str] = []
    images: list[list] = [[None] * T for _ in range(V)]
    parts = None            # a fused detector's back-ends' own landmarks (V, T, K, L, 2)
    with rep.bar(V * T, "detecting landmarks") as bar:
        for v, view in enumerate(views):
            for t in range(T):
                try:
                    img = view.image(t)
                except FileNotFoundError as e:
                    warnings.append(f"{view.prim or view.name} at time {capture.times[t]:g}: image {e.args[0]} is "
                                    f"missing or unreadable; its landmarks are missing in that frame")
                    img = None
                images[v][t] = img
                if img is not None:
                    # the face the capture scanned: where its scan projects into this view
                    d = det.detect(img, near=_scan_centre(capture, view, t))
                    if d is None:
                        warnings.append(f"{view.prim or view.name} at time {capture.times[t]:g}: no face found; its "
                                        f"landmarks are missing in that frame")
                    else:
                        pixels[v, t], conf[v, t], detected[v, t] = d.points, d.confidence, True
                        if d.parts is not None:
                            if parts is None:
                                parts = np.full((V, T) + d.parts.shape, np.nan)
                            parts[v, t] = d.parts
                bar.update(1)
    if parts is not None:
        pixels = np.where(detected[..., None, None], _steadiness_weighted(parts), pixels)
    return pixels, conf, detected, images, warnings


def _steadiness_weighted(parts: np.ndarray) -> np.ndarray:
    """Several back-ends' landmarks of the same views and frames, parts (V, T, K, L, 2) pixels (NaN where one found
    none), combined as (V, T, L, 2): each back-end's landmark weighed by the inverse of its frame-to-frame
    variance in that view (the mean square of its track's second differences over the frames, which the face's
    own motion adds to every back-end alike), so a noisier detector counts less. With fewer than three second
    differences to go on, the back-ends weigh alike.
    """
    acc = parts[:, 2:] - 2.0 * parts[:, 1:-1] + parts[:, :-2]            # (V, T-2, K, L, 2)
    sq = (acc ** 2).sum(-1)
    n = np.isfinite(sq).sum(1)                                            # (V, K, L)
    with np.errstate(invalid="ignore", divide="ignore"):
        var = np.where(n >= 3, np.nansum(sq, axis=1) / np.maximum(n, 1), np.nan)
        w = 1.0 / np.maximum(var, 1e-6)
    # where any back-end's variance is unknown, all weigh alike
    w = np.where(np.isfinite(var).all(1, keepdims=True), w, 1.0)[:, None, :, :, None]   # (V, 1, K, L, 1)
    have = np.isfinite(parts)
    num = np.where(have, parts * w, 0.0).sum(2)
    den = np.where(have, w, 0.0).sum(2)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.maximum(den, 1e-300), np.nan)


def _scan_centre(capture: Capture, view, t: int):
    """(x, y) pixels where frame t's scan centre (its median point) projects into the view, or None."""
    scan = capture.scans[t]
    if len(scan) == 0:
        return None
    uv, _ = view.cameras[t].project(np.median(np.asarray(scan, np.float64), axis=0)[None])
    return tuple(float(x) for x in uv[0]) if np.isfinite(uv).all() else None


def _lift(capture, s, views, pixels, images, conf, detected, offsets, device, rep):
    """The 2-D tracks (V, T, L, 2), flow-refined, lifted onto every frame's scan: (refined pixels, key points
    (T, L, 3) float32, confidence (T, L) float32), with spikes removed and the calibration applied.
    """
    T, V, L = capture.frames, len(views), ibug.COUNT
    if s.optical_flow:
        refined = np.stack([refine_with_flow(images[v], pixels[v], weight=s.flow_weight,
                                             max_error_px=s.flow_max_error_px) for v in range(V)])
    else:
        refined = pixels
    kp = np.full((T, L, 3), np.nan, np.float32)
    kconf = np.zeros((T, L), np.float32)
    with rep.bar(T, "lifting landmarks") as bar:
        for t in range(T):
            if detected[:, t].any():
                P, c = lift_landmarks(capture.scans[t], [vw.cameras[t] for vw in views], refined[:, t],
                                      mm_per_unit=capture.mm_per_unit, device=device, settings=s.lift,
                                      confidence=conf[:, t])
                kp[t], kconf[t] = P.astype(np.float32), c.astype(np.float32)
            bar.update(1)
    if s.despike_mm > 0:
        spikes = despike(kp, s.despike_mm / capture.mm_per_unit)
        kp[spikes] = np.nan
        kconf[spikes] = 0.0
    if offsets is not None:
        kp = apply_calibration(kp, offsets, capture.scans, device=device).astype(np.float32)
    out = _left_out(s)
    kp[:, out] = np.nan
    kconf[:, out] = 0.0
    return refined, kp, kconf


def _left_out(s: LandmarkSettings) -> np.ndarray:
    """The iBUG ids (int64) a detector's landmarks leave out: the points that mark a silhouette or an opening's
    edge rather than a point of skin (the jaw contour but for its chin, the inner lip), unless asked for.
    """
    contour = [] if s.contour else [i for i in ibug.CONTOUR if s.chin == "off" or i not in ibug.CHIN_CONTOUR]
    return np.array(contour + ([] if s.inner_lip else list(ibug.INNER_LIP)), np.int64)


def _optional(s: LandmarkSettings) -> np.ndarray | None:
    """The iBUG ids (int64) the tracker may leave out where the scans say they do not help (Capture.optional_keypoints):
    the chin's contour landmarks with --chin auto, unless the whole contour is asked for.
    """
    return np.array(ibug.CHIN_CONTOUR, np.int64) if s.chin == "auto" and not s.contour else None
