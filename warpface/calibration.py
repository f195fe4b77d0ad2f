"""Landmark calibration: per-landmark offsets that carry a detector's landmark definitions onto the ones a studio
wants (its template's), fitted once on a capture with known landmarks (`warpface calibrate`).

Offsets are expressed in a face-aligned similarity frame (:func:`face_frame`), so they follow the head. Shapes:
T frames, 68 iBUG landmarks; stage units.
"""
from __future__ import annotations

import json
import os

import numpy as np

from . import ibug
from .errors import WarpfaceError

__all__ = ["face_frame", "fit_calibration", "apply_calibration", "save_calibration", "load_calibration",
           "calibrate_capture"]


def face_frame(points: np.ndarray):
    """A similarity frame of a face from its 68 landmarks (68, 3): (origin (3,), axes (3, 3) as columns x, y, z,
    scale = the distance between the eye centres). x runs from the image-left eye to the other, y from the mouth up
    to the eyes, z out of the face. None when fewer than 3 points of an eye or of the mouth are present.
    """
    groups = [points[i][np.isfinite(points[i]).all(1)] for i in (ibug.RIGHT_EYE, ibug.LEFT_EYE, ibug.MOUTH)]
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
    origin = np.nanmean(points[ibug.INNER[0]:], 0)
    return origin, np.stack([x, y, z], 1), scale


def fit_calibration(lifted: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Per-landmark offsets (68, 3) in face-frame units: the median over frames of wanted - lifted, expressed in
    each frame's :func:`face_frame` of the lifted landmarks. lifted, wanted: (T, 68, 3); NaN rows are skipped.
    """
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
    scan point). Frames without a face frame are left as they are.
    """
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
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump({"format": "warpface-landmark-calibration", "version": 1, "offsets": np.round(offsets, 6).tolist(),
                   **{k: str(v) for k, v in info.items()}}, f, indent=1)
    os.replace(tmp, path)


def load_calibration(path: str) -> np.ndarray:
    """Offsets (68, 3) from :func:`save_calibration`'s JSON; WarpfaceError naming the file when it is not one."""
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


def calibrate_capture(path: str, out: str, *, backend: str | None, combine: str, frames: str | None,
                      device: str | None, quiet: bool, version: str) -> tuple[int, float]:
    """`warpface calibrate`: detect landmarks in the images of the capture at ``path``, fit the offsets that carry
    them onto its own key points (the 68 iBUG landmarks as the studio defines them) and save them to ``out``.
    Returns (frames used, the median distance (mm) of the inner 51 before calibration).
    """
    from .detection import detect_keypoints
    from .device import resolve_device
    from .progress import Reporter
    from .settings import CaptureSettings, LandmarkSettings, LiftSettings
    from .usd import read_capture
    sel = CaptureSettings(frames=frames)
    wanted_cap = read_capture(path, sel)
    if wanted_cap.keypoints is None:
        raise WarpfaceError(f"{path}: no key-points prim at {wanted_cap.keypoints_prim}; calibration needs the "
                            f"wanted landmarks beside the images (warpface synth --write-landmarks writes them)")
    ids = [int(i) for i in wanted_cap.keypoint_ids]
    if not set(ibug.INNER.tolist()) <= set(ids):
        raise WarpfaceError(f"{path}: {wanted_cap.keypoints_prim} must hold the iBUG landmarks (ids 0-67, at "
                            f"least 17-67), found ids {min(ids)}-{max(ids)} ({len(ids)} points)")
    wanted = np.full((wanted_cap.frames, ibug.COUNT, 3), np.nan)
    for c, i in enumerate(ids):
        if 0 <= i < ibug.COUNT:
            wanted[:, i] = wanted_cap.keypoints[:, c]
    report = Reporter(quiet)
    ls = LandmarkSettings(backend=backend, lift=LiftSettings(combine=combine), contour=True, inner_lip=True)
    cap, rep = detect_keypoints(read_capture(path, sel, detect=True), ls, device=resolve_device(device),
                                report=report)
    for w in rep.warnings:
        report.warn(w)
    try:
        off = fit_calibration(cap.keypoints.astype(np.float64), wanted)
    except ValueError as e:
        raise WarpfaceError(f"{path}: {e}") from None
    inner = np.linalg.norm(cap.keypoints - wanted, axis=-1)[:, ibug.INNER[0]:]
    before = float(np.nanmedian(inner) * cap.mm_per_unit)
    save_calibration(out, off, {"detector": cap.keypoints_prim, "capture": os.path.abspath(path),
                                "frames": cap.frames, "lift": combine, "version": version,
                                "median_error_mm_before": f"{before:.3f}"})
    return cap.frames, before
