"""Key points from images: detect 2-D landmarks in every camera's image, stabilise them over time with pyramidal
Lucas-Kanade flow, and lift them onto each frame's scan (paper sections 3 and 5.1).

Shapes: T frames, V views, L = 68 iBUG landmarks. Pixels (x right, y down); 3-D points in stage units.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .capture import Capture
from .detectors import Detector, make_detector
from .lift import LiftSettings, lift_landmarks
from .progress import Reporter

__all__ = ["LandmarkSettings", "LandmarkReport", "detect_keypoints", "IBUG68_NAMES", "face_frame", "fit_calibration",
           "apply_calibration", "load_calibration", "save_calibration", "scan_views", "despike"]

IBUG68_NAMES = ([f"jaw_{i:02d}" for i in range(17)] + [f"brow_r_{i}" for i in range(5)] + [f"brow_l_{i}" for i in range(5)]
                + [f"nose_bridge_{i}" for i in range(4)] + [f"nose_base_{i}" for i in range(5)]
                + [f"eye_r_{i}" for i in range(6)] + [f"eye_l_{i}" for i in range(6)]
                + [f"lip_outer_{i:02d}" for i in range(12)] + [f"lip_inner_{i}" for i in range(8)])


@dataclass(frozen=True, kw_only=True)
class LandmarkSettings:
    """Detection and lifting of image landmarks.

    backend:     'dlib', 'mediapipe', 'opencv-lbf:PATH' or None for the first installed.
    optical_flow: refine each view's 2-D landmarks between frames with pyramidal Lucas-Kanade (cv2).
    flow_weight: weight of the flow-carried position against the new detection (0 = detection only).
    flow_max_error_px: forward-backward flow error above which the flow is not trusted.
    despike_mm:  a lifted landmark further than this from the median of its own trajectory over the 5 frames
                 around it is a spike (a ray that found the wrong surface) and is marked missing there; 0 = off.
    lift:        see :class:`warpface.lift.LiftSettings`.
    calibration: per-landmark offsets (68, 3) in face-frame units (see :func:`fit_calibration`) that map the
                 detector's landmark definitions onto the wanted ones, or None.
    contour:     keep the 17 jaw-contour landmarks. They mark the silhouette, not a point of the skin, so they
                 slide over the face as it turns or the jaw opens; by default they are marked missing (NaN).
    """

    backend: str | None = None
    optical_flow: bool = True
    flow_weight: float = 1.0
    flow_max_error_px: float = 1.0
    despike_mm: float = 5.0
    lift: LiftSettings = field(default_factory=LiftSettings)
    calibration: np.ndarray | None = None
    contour: bool = False


@dataclass
class LandmarkReport:
    """What detection found. pixels (V, T, L, 2) NaN where not detected; detected (V, T) bool;
    jitter_px: RMS frame-to-frame second difference of the 2-D tracks before and after flow refinement;
    jitter_mm: the same for the lifted 3-D trajectories; warnings: one line per problem frame."""

    pixels: np.ndarray
    detected: np.ndarray
    confidence: np.ndarray
    jitter_px: tuple
    jitter_mm: float
    warnings: list

    def summary(self) -> str:
        V, T = self.detected.shape
        return (f"landmarks: a face in {int(self.detected.sum())} of {V * T} images ({V} views x {T} frames); "
                f"2-D jitter {self.jitter_px[0]:.2f} px -> {self.jitter_px[1]:.2f} px with flow; "
                f"3-D jitter {self.jitter_mm:.2f} mm")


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
    none."""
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


def _flow_refine(images: list, pixels: np.ndarray, s: LandmarkSettings) -> np.ndarray:
    """Blend each frame's detections (T, L, 2) with the previous frame's refined points carried by LK flow."""
    import cv2
    out = pixels.copy()
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    for t in range(1, len(images)):
        prev, cur = images[t - 1], images[t]
        p0 = out[t - 1]
        ok0 = np.isfinite(p0).all(1)
        if prev is None or cur is None or not ok0.any() or prev.shape != cur.shape:
            continue
        q = p0[ok0].astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, q, None, **lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, None, **lk)
        fb = np.linalg.norm(back.reshape(-1, 2) - q.reshape(-1, 2), axis=1)
        good = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < s.flow_max_error_px)
        flowed = np.full_like(p0, np.nan)
        flowed[np.flatnonzero(ok0)[good]] = p1.reshape(-1, 2)[good]
        det = pixels[t]
        has_det, has_flow = np.isfinite(det).all(1), np.isfinite(flowed).all(1)
        both = has_det & has_flow
        w = float(s.flow_weight)
        out[t, both] = (det[both] + w * flowed[both]) / (1.0 + w)
        # a flowed point without a detection is not used: flow alone drifts
    return out


def detect_keypoints(capture: Capture, settings: LandmarkSettings | None = None, *, device: str = "cpu",
                     detector: Detector | None = None, report: Reporter | None = None) -> LandmarkReport:
    """Fill ``capture.keypoints`` (T, 68, 3) from the images of ``capture.views``.

    A frame whose image is missing, or where no face is found, is reported in the returned warnings (and in
    ``capture.warnings``) and its landmarks are missing (NaN) in that view; the run goes on."""
    s = settings or LandmarkSettings()
    views = capture.views or []
    if not views:
        raise ValueError("detect_keypoints: the capture has no cameras with images")
    own = detector is None
    det = detector or make_detector(s.backend)
    try:
        return _detect(capture, s, views, det, device, report)
    finally:
        if own:
            det.close()


def _detect(capture, s, views, det, device, report) -> LandmarkReport:
    T, V, L = capture.frames, len(views), 68
    rep = report or Reporter(quiet=True)
    pixels = np.full((V, T, L, 2), np.nan)
    conf = np.zeros((V, T, L))
    detected = np.zeros((V, T), bool)
    warnings: list[str] = []
    images: list[list] = [[None] * T for _ in range(V)]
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
                    d = det.detect(img)
                    if d is None:
                        warnings.append(f"{view.prim or view.name} at time {capture.times[t]:g}: no face found; its "
                                        f"landmarks are missing in that frame")
                    else:
                        pixels[v, t], conf[v, t], detected[v, t] = d.points, d.confidence, True
                bar.update(1)
    refined = np.stack([_flow_refine(images[v], pixels[v], s) for v in range(V)]) if s.optical_flow else pixels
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
    if s.calibration is not None:
        kp = apply_calibration(kp, s.calibration, capture.scans, device=device).astype(np.float32)
    if not s.contour:
        kp[:, :17] = np.nan
        kconf[:, :17] = 0.0
    capture.keypoints = kp
    capture.keypoint_ids = np.arange(L, dtype=np.int64)
    capture.keypoint_names = list(IBUG68_NAMES)
    capture.keypoint_confidence = kconf
    capture.keypoints_prim = f"(detected: {det.name})"
    capture.warnings.extend(warnings)
    capture.check_keypoints(ignore=None if s.contour else np.arange(17))
    return LandmarkReport(pixels=refined, detected=detected, confidence=kconf,
                          jitter_px=(_jitter(pixels), _jitter(refined)),
                          jitter_mm=_jitter(kp.astype(np.float64)) * capture.mm_per_unit, warnings=warnings)


_LEFT_EYE, _RIGHT_EYE, _MOUTH = np.arange(36, 42), np.arange(42, 48), np.arange(48, 68)


def face_frame(points: np.ndarray):
    """A similarity frame of a face from its 68 landmarks (68, 3): (origin (3,), axes (3, 3) as columns x, y, z,
    scale = the distance between the eye centres). x runs from the image-left eye to the other, y from the mouth up
    to the eyes, z out of the face. None when fewer than 3 points of an eye or of the mouth are present."""
    groups = [points[i][np.isfinite(points[i]).all(1)] for i in (_LEFT_EYE, _RIGHT_EYE, _MOUTH)]
    if min(len(g) for g in groups) < 3:
        return None
    # the full groups' centres, from the points present: missing ones are replaced by the group's own mean
    el, er, mo = (g.mean(0) for g in groups)
    x = er - el
    scale = float(np.linalg.norm(x))
    if scale <= 0:
        return None
    x /= scale
    y = 0.5 * (el + er) - mo
    y -= x * (x @ y)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    origin = np.nanmean(points[17:], 0)
    return origin, np.stack([x, y, z], 1), scale


def fit_calibration(lifted: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Per-landmark offsets (68, 3) in face-frame units: the median over frames of wanted - lifted, expressed in
    each frame's :func:`face_frame` of the lifted landmarks. lifted, wanted: (T, 68, 3); NaN rows are skipped."""
    offs = []
    for P, Q in zip(lifted, wanted):
        f = face_frame(P)
        if f is None:
            continue
        _, A, sc = f
        offs.append(((Q - P) @ A) / sc)
    if not offs:
        raise ValueError("fit_calibration: no frame has the eyes and mouth it needs")
    return np.nanmedian(np.stack(offs), axis=0)


def apply_calibration(keypoints: np.ndarray, offsets: np.ndarray, scans: list, *, device: str) -> np.ndarray:
    """Move lifted landmarks (T, 68, 3) by calibration offsets (68, 3), then back onto each frame's scan (nearest
    scan point). Frames without a face frame are left as they are."""
    from .nearest import PointIndex
    out = np.array(keypoints, np.float64)
    for t, P in enumerate(out):
        f = face_frame(P)
        if f is None:
            continue
        _, A, sc = f
        Q = P + sc * (np.nan_to_num(offsets) @ A.T)
        ok = np.isfinite(Q).all(1)
        if ok.any() and len(scans[t]):
            idx = PointIndex(scans[t], device=device)
            _, j = idx.nearest(Q[ok].astype(np.float32))
            Q[ok] = np.asarray(scans[t], np.float64)[j.numpy()]
        out[t] = Q
    return out


def save_calibration(path: str, offsets: np.ndarray, info: dict) -> None:
    """Write offsets (68, 3) and provenance strings to a JSON file, atomically."""
    import json
    import os
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump({"format": "warpface-landmark-calibration", "version": 1, "offsets": np.round(offsets, 6).tolist(),
                   **{k: str(v) for k, v in info.items()}}, f, indent=1)
    os.replace(tmp, path)


def load_calibration(path: str) -> np.ndarray:
    """Offsets (68, 3) from :func:`save_calibration`'s JSON; WarpfaceError naming the file when it is not one."""
    import json
    from .errors import WarpfaceError
    try:
        with open(path) as f:
            d = json.load(f)
        off = np.asarray(d["offsets"], np.float64)
    except FileNotFoundError:
        raise WarpfaceError(f"{path}: no such calibration file") from None
    except (ValueError, KeyError, TypeError) as e:
        raise WarpfaceError(f"{path}: not a warpface landmark calibration ({type(e).__name__})") from None
    if off.shape != (68, 3):
        raise WarpfaceError(f"{path}: offsets have shape {off.shape}, expected (68, 3)")
    return off


def scan_views(capture: Capture, *, cameras: int = 3, spread_deg: float = 30.0, image_size=(512, 512),
               forward=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0), device: str = "cpu") -> list:
    """Views of the scan itself, for captures with neither key points nor images: each frame's points are splatted
    into ``cameras`` virtual cameras (an arc of +-``spread_deg`` around ``forward``, the direction the face looks) and
    shaded by their normals. The detectors then see a grey render of the scan.

    Returns V :class:`warpface.cameras.View` with in-memory images (H, W) uint8."""
    from .cameras import View, camera_rig, frame_points
    from .nearest import PointIndex
    from .render import point_lighting, splat
    centre, radius = frame_points(capture.scans[capture.reference], forward, up, percentile=2.0)
    fwd, upv = np.asarray(forward, np.float64), np.asarray(up, np.float64)
    yaws = np.linspace(-spread_deg, spread_deg, cameras) if cameras > 1 else np.zeros(1)
    rig = camera_rig(centre, radius, 4.0 * radius, yaws_deg=tuple(yaws), image_size=image_size, up=upv, forward=fwd,
                     fill=0.95)
    import cv2
    images = [[None] * capture.frames for _ in rig]
    for t, P in enumerate(capture.scans):
        P = np.asarray(P, np.float64)
        idx = PointIndex(P, device=device)
        n = idx.normals().numpy()
        for v, cam in enumerate(rig):
            lam, spacing_px = point_lighting(P, n, cam, cell=idx.cell, centre=centre)
            # a splat a little under the point spacing, then the remaining pinholes filled from their neighbours
            r = int(np.clip(np.floor(0.6 * spacing_px), 1, 4))
            img, _ = splat(P, 0.12 + 0.88 * lam, cam, device=device, radius=r, tolerance=2.0 * idx.cell)
            w = np.isfinite(img).astype(np.float32)
            val = np.nan_to_num(img, nan=0.0).astype(np.float32)
            sig = max(1.0, spacing_px)
            wb = cv2.GaussianBlur(w, (0, 0), sig)
            vb = cv2.GaussianBlur(val * w, (0, 0), sig)
            fill = np.where(w > 0, val, np.where(wb > 0.25, vb / np.maximum(wb, 1e-6), 0.0))
            images[v][t] = cv2.medianBlur(np.clip(fill * 0.8 * 255.0, 0, 255).astype(np.uint8), 3)
    return [View(name=f"render{v}", prim="", cameras=[cam] * capture.frames, images=[None] * capture.frames,
                 image_arrays=images[v]) for v, cam in enumerate(rig)]
