"""Captures that look like real 4D sequences, made from the ICT-FaceKit model in ../shared/data/ict-face, with the
ground truth kept; and their scores against the simplest references.

    python benchmarks/realistic.py [--set tune|holdout] [--only NAME] [--tracker-args "--no-head-motion"]
                                   [--landmark-noise-mm MM]

What makes them unlike the shared bench's captures, as a registered 4D face dataset is:
- a face mask only (cheek to cheek, brows to chin: no scalp, neck or ears), sampled afresh every frame;
- speech-like motion: mouth shapes switching at 4-6 Hz with small amplitudes, blinks, small head motion;
- landmark schemes that are not iBUG 68: the inner 51 (iBUG ids 17-67), 67 points in a dataset's own numbering
  (ids 100-166, the jaw outline included, in another order), 51 points with no ids at all;
- registration-like surface noise: smooth bumps along the normal that change every frame, besides sensor noise;
- with --texture, a skin pattern that moves with the skin, as per-point colours (a textured capture's
  primvars:displayColor), seen through a per-frame exposure change and sensor noise.

Scores, mm over the non-reference frames: true (distance to where that skin went), its normal and tangential parts
(tangential = sqrt(true^2 - normal^2) per point), for warpface and for two references measured in the same run:
no motion, and a landmark thin-plate RBF with an affine term in the world frame (scipy; the paper's initial step).
normal_floor is the scans' own distance from the true surface where the tracked points belong (the registration
bumps; the sensor noise averages out): a tracker that follows the scan surface exactly has that normal error.
The "tune" cases may be used to choose methods; the "holdout" cases (other identities, motions and seeds) are for
reporting only. --landmark-noise-mm gives every case that landmark noise instead of its own (0: exact landmarks),
to tell how much of an error the landmarks' noise is.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import table  # noqa: E402

NPZ = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "ict-face",
                   "ict_face_light.npz")
VISEMES = ({"jawOpen": 0.35}, {"mouthFunnel": 0.5, "jawOpen": 0.1}, {"mouthPucker": 0.5},
           {"mouthStretch_L": 0.35, "mouthStretch_R": 0.35, "jawOpen": 0.15}, {"mouthClose": 0.3, "jawOpen": 0.2},
           {"mouthSmile_L": 0.3, "mouthSmile_R": 0.3, "jawOpen": 0.12}, {"mouthRollLower": 0.4},
           {"mouthLowerDown_L": 0.4, "mouthLowerDown_R": 0.4, "jawOpen": 0.1}, {})


@dataclass(frozen=True)
class Case:
    """One simulated capture: a face mask, speech, a landmark scheme, noise."""

    name: str
    identity_seed: int = 0
    frames: int = 24
    points: tuple = (30_000, 60_000)     # per frame, drawn afresh in this range
    scheme: str = "ibug68"               # ibug68 | inner51 | scheme67 | noids51
    landmark_noise_mm: float = 1.0
    sensor_noise_mm: float = 0.1
    bumps_mm: float = 0.2                # registration-like smooth noise along the normal, per frame
    head_deg: float = 2.0                # peak yaw; pitch 0.6 of it
    head_mm: float = 3.0
    viseme_hz: float = 5.0
    mask_top_cm: float = 2.5             # how far above the brows the mask reaches (a tight mask has little forehead)
    texture: float = 0.0                 # the skin's luminance contrast (0: an untextured capture, no colours)
    fps: float = 30.0
    seed: int = 0


TUNE = [Case("mask-ibug68", identity_seed=1, seed=1), Case("mask-inner51", identity_seed=2, scheme="inner51", seed=2),
        Case("mask-scheme67", identity_seed=3, scheme="scheme67", seed=3),
        Case("mask-noids51", identity_seed=4, scheme="noids51", seed=4),
        Case("mask-noisy", identity_seed=5, landmark_noise_mm=2.0, sensor_noise_mm=0.2, points=(100_000, 120_000),
             seed=5),
        Case("mask-tight-still", identity_seed=6, mask_top_cm=0.5, head_deg=0.3, head_mm=0.5, scheme="scheme67",
             seed=6)]
HOLDOUT = [Case("hold-ibug68", identity_seed=21, seed=21, viseme_hz=4.0, frames=30),
           Case("hold-scheme67", identity_seed=22, scheme="scheme67", seed=22, viseme_hz=6.0, frames=30),
           Case("hold-inner51", identity_seed=23, scheme="inner51", seed=23, head_deg=3.0, frames=30),
           Case("hold-noids51", identity_seed=24, scheme="noids51", seed=24, landmark_noise_mm=1.5, frames=30),
           Case("hold-tight", identity_seed=25, mask_top_cm=0.8, head_deg=1.0, head_mm=1.0, seed=25, frames=30)]


class Face:
    """The ICT model (cm): neutral (V, 3), identity and expression deltas, the 68 landmark vertices, triangles."""

    def __init__(self, path: str = NPZ):
        d = np.load(path)
        self.neutral = d["neutral"].astype(np.float64)
        self.ident = d["identity_deltas"].astype(np.float64)
        self.expr = d["expression_deltas"].astype(np.float64)
        self.names = [str(s) for s in d["expression_names"]]
        self.landmarks = d["landmarks68"].astype(np.int64)
        quads = d["face_vertex_indices"].reshape(-1, 4)[: int(d["face_polygon_end"])]
        self.tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]).astype(np.int64)

    def shape(self, identity: np.ndarray, weights: dict) -> np.ndarray:
        v = self.neutral + np.tensordot(identity, self.ident[: len(identity)], axes=1)
        for k, w in weights.items():
            v = v + w * self.expr[self.names.index(k)]
        return v


def mask_triangles(face: Face, v: np.ndarray, top_cm: float = 2.5) -> np.ndarray:
    """The face mask's triangles of a shape v (V, 3): inside an ellipse through the jaw outline and top_cm above the
    brows, facing forward (no ears, scalp, neck or the mouth's inside).
    """
    lm = v[face.landmarks]
    centre = lm[30]                                       # nose tip
    half_w = 0.5 * np.linalg.norm(lm[16] - lm[0]) * 1.02
    top, bottom = lm[19, 1] + top_cm, lm[8, 1] - 0.3      # above the brows, just below the chin
    c = v[face.tris].mean(1)
    n = np.cross(v[face.tris[:, 1]] - v[face.tris[:, 0]], v[face.tris[:, 2]] - v[face.tris[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    ry = np.where(c[:, 1] > centre[1], top - centre[1], centre[1] - bottom)
    inside = ((c[:, 0] - centre[0]) / half_w) ** 2 + ((c[:, 1] - centre[1]) / ry) ** 2 <= 1.0
    return face.tris[inside & (n[:, 2] > 0.15) & (c[:, 2] > lm[0, 2] - 1.0)]


def speech_weights(case: Case, rng: np.random.Generator) -> list[dict]:
    """Per-frame expression weights: visemes switching at viseme_hz with smooth transitions, and blinks."""
    T = case.frames
    per = case.fps / case.viseme_hz
    keys = [VISEMES[int(i)] for i in rng.integers(0, len(VISEMES), size=int(T / per) + 3)]
    amp = rng.uniform(0.6, 1.2, size=len(keys))
    out = []
    blink_at = set()
    t = int(rng.integers(3, 10))
    while t < T:
        blink_at.update(range(t, t + 4))
        t += int(rng.integers(40, 80))
    for f in range(T):
        u = f / per
        k, a = int(u), u - int(u)
        s = 0.5 - 0.5 * np.cos(np.pi * a)                 # smooth transition between keys
        w = {}
        for key, g in ((keys[k], (1 - s) * amp[k]), (keys[k + 1], s * amp[k + 1])):
            for name, x in key.items():
                w[name] = w.get(name, 0.0) + g * x
        if f in blink_at:
            b = np.sin(np.pi * (min(blink_at, key=lambda x: abs(x - f)) - f + 2) / 4) ** 2
            w["eyeBlink_L"] = w["eyeBlink_R"] = float(max(b, 0.3))
        out.append(w)
    return out


def _rot(yaw: float, pitch: float) -> np.ndarray:
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    return np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]]) @ np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])


def _sample(v, tris, n, rng):
    a = np.linalg.norm(np.cross(v[tris[:, 1]] - v[tris[:, 0]], v[tris[:, 2]] - v[tris[:, 0]]), axis=1)
    tri = rng.choice(len(tris), size=n, p=a / a.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return tri, np.stack([1 - s, s * (1 - r2), s * r2], 1)


def _at(v, tris, tri, bary):
    return np.einsum("nk,nkd->nd", bary, v[tris[tri]])


def _normals(v, tris, tri):
    n = np.cross(v[tris[tri, 1]] - v[tris[tri, 0]], v[tris[tri, 2]] - v[tris[tri, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _bumps(p, rng, amp_cm):
    """A smooth field over points p (n, 3): a few Gaussian bumps 2-4 cm wide, amplitude about amp_cm. Returns the
    field at p (n,) and the field itself (a function of points (m, 3)).
    """
    bumps = []
    for _ in range(6):
        c = p[rng.integers(len(p))]
        r = rng.uniform(2.0, 4.0)
        bumps.append((c, r, rng.normal(scale=amp_cm)))

    def field(x):
        out = np.zeros(len(x))
        for c, r, a in bumps:
            out += a * np.exp(-(((x - c) ** 2).sum(1)) / (r * r))
        return out
    return field(p), field


def skin_albedo(identity_seed: int, contrast: float):
    """A skin-like luminance pattern fixed to the skin: a function of the neutral face's points (n, 3) cm -> (n,),
    mean 0.5, spread ``contrast``: 64 plane waves with wavelengths 1.5-15 mm in random directions, the longer ones
    stronger (pores, freckles and blotches have no single scale), each identity its own.
    """
    rng = np.random.default_rng(5000 + identity_seed)
    K = 64
    wavelength = np.exp(rng.uniform(np.log(0.15), np.log(1.5), K))
    d = rng.normal(size=(K, 3))
    omega = d / np.linalg.norm(d, axis=1, keepdims=True) * (2 * np.pi / wavelength)[:, None]
    amp = wavelength ** 0.7
    amp *= contrast / np.sqrt((amp ** 2).sum() / 2)
    phase = rng.uniform(0, 2 * np.pi, K)
    return lambda X: 0.5 + (np.cos(X @ omega.T + phase) * amp).sum(1)


def landmark_scheme(case: Case, lm68: np.ndarray):
    """The case's landmarks from the 68 (T, 68, 3): (landmarks (T, K, 3), ids (K,) or None for no ids)."""
    if case.scheme == "ibug68":
        return lm68, np.arange(68)
    if case.scheme == "inner51":
        return lm68[:, 17:], np.arange(17, 68)
    if case.scheme == "scheme67":
        keep = np.delete(np.arange(68), 64)                # one inner-lip corner fewer, another order
        order = np.random.default_rng(67).permutation(len(keep))
        return lm68[:, keep[order]], 100 + np.arange(len(keep))
    if case.scheme == "noids51":
        return lm68[:, 17:], None
    raise ValueError(case.scheme)


def make_case(face: Face, case: Case) -> dict:
    """The capture and its truth: scans (T arrays (n_t, 3) cm), landmarks (T, K, 3), ids (K,) or None, truth
    (T, N0, 3) of the reference scan's points and truth_normals (T, N0, 3), poses [(R, t)], times (T,).
    """
    rng = np.random.default_rng(case.seed)
    identity = np.random.default_rng(1000 + case.identity_seed).normal(size=100)
    weights = speech_weights(case, rng)
    T = case.frames
    ts = np.arange(T) / case.fps
    base = face.shape(identity, {})
    tris = mask_triangles(face, base, case.mask_top_cm)
    scans, lms, verts, poses, fields, material = [], [], [], [], [], []
    for f in range(T):
        yaw = np.radians(case.head_deg) * np.sin(2 * np.pi * 0.4 * ts[f])
        pitch = 0.6 * np.radians(case.head_deg) * np.sin(2 * np.pi * 0.25 * ts[f] + 1.0)
        R = _rot(yaw, pitch)
        tr = 0.1 * case.head_mm * np.array([np.sin(2 * np.pi * 0.3 * ts[f]), 0.5 * np.sin(2 * np.pi * 0.2 * ts[f]), 0.0])
        v = face.shape(identity, weights[f]) @ R.T + tr
        verts.append(v)
        poses.append((R, tr))
        n = int(rng.integers(case.points[0], case.points[1] + 1))
        tri, bary = _sample(v, tris, n, rng)
        p = _at(v, tris, tri, bary)
        material.append(_at(base, tris, tri, bary))
        nrm = _normals(v, tris, tri)
        bump, field = _bumps(p, rng, 0.1 * case.bumps_mm)
        fields.append(field)
        p = p + (bump[:, None] + rng.normal(scale=0.1 * case.sensor_noise_mm, size=(n, 1))) * nrm
        if f == 0:
            ref = (tri, bary)
        scans.append(p.astype(np.float32))
        lms.append(v[face.landmarks] + rng.normal(scale=0.1 * case.landmark_noise_mm, size=(68, 3)))
    landmarks, ids = landmark_scheme(case, np.stack(lms))
    colours = None
    if case.texture > 0:
        # the skin's pattern where each point is, seen through a per-frame exposure change and 2 % sensor noise
        albedo = skin_albedo(case.identity_seed, case.texture)
        colours = [((1.0 + 0.05 * np.sin(1.7 * f)) * albedo(X) + rng.normal(scale=0.02, size=len(X))).astype(np.float32)
                   for f, X in enumerate(material)]
    tri0, bary0 = ref
    truth = np.stack([_at(v, tris, tri0, bary0) for v in verts])
    normals = np.stack([_normals(v, tris, tri0) for v in verts])
    # the scan surface's own distance from the truth where the tracked points belong (its registration bumps;
    # a fitted plane averages the sensor noise out): the normal error of a tracker that follows the scan exactly
    floor = np.mean([np.abs(fields[f](truth[f])).mean() for f in range(1, T)]) if T > 1 else 0.0
    return dict(scans=scans, landmarks=landmarks.astype(np.float32), ids=ids, truth=truth, truth_normals=normals,
                poses=poses, times=np.arange(T, dtype=np.float64), fps=case.fps, normal_floor=10.0 * floor,
                material=material, colours=colours)


def capture_of(sim: dict, name: str):
    """A warpface Capture of a simulated case (landmarks without ids are numbered by their order, as the reader
    does, and marked as such).
    """
    from warpface import Capture
    ids = sim["ids"]
    return Capture(path=name, scan_prim="/Capture/scan", keypoints_prim="/Capture/landmarks", times=sim["times"],
                   scans=sim["scans"], keypoints=sim["landmarks"],
                   keypoint_ids=np.arange(sim["landmarks"].shape[1]) if ids is None else np.asarray(ids),
                   keypoint_ids_authored=ids is not None, meters_per_unit=0.01,
                   time_codes_per_second=sim["fps"], frames_per_second=sim["fps"], colours=sim.get("colours"))


def score(points: np.ndarray, sim: dict) -> dict:
    """True / normal / tangential mean mm of tracked reference points (T, N0, 3) over the non-reference frames."""
    d = points[1:] - sim["truth"][1:]
    true = np.linalg.norm(d, axis=-1)
    normal = np.abs((d * sim["truth_normals"][1:]).sum(-1))
    tang = np.sqrt(np.maximum(true ** 2 - normal ** 2, 0.0))
    return dict(true=10 * true.mean(), normal=10 * normal.mean(), tangential=10 * tang.mean())


def landmark_tps(sim: dict) -> np.ndarray:
    """The reference: a thin-plate RBF with an affine term of the landmark displacements, world frame (scipy)."""
    from scipy.interpolate import RBFInterpolator
    P0 = sim["scans"][0].astype(np.float64)
    L = sim["landmarks"].astype(np.float64)
    out = [P0]
    for t in range(1, len(L)):
        f = RBFInterpolator(L[0], L[t] - L[0], kernel="thin_plate_spline", degree=1)
        out.append(P0 + f(P0))
    return np.stack(out)


def run(case: Case, face: Face, settings, device: str) -> list[dict]:
    """Warpface and the two references on one case: rows of scores."""
    import warpface
    sim = make_case(face, case)
    cap = capture_of(sim, case.name)
    t0 = time.perf_counter()
    res = warpface.track(cap, settings)
    secs = time.perf_counter() - t0
    n0 = sim["truth"].shape[1]
    rows = []
    for label, P, s in (("warpface", res.points[:, :n0], secs),
                        ("no motion", np.broadcast_to(sim["scans"][0][None].astype(np.float64), sim["truth"].shape), 0),
                        ("landmark TPS", landmark_tps(sim)[:, :n0], 0)):
        sc = score(np.asarray(P, np.float64), sim)
        rows.append(dict(case=case.name, method=label, true=f"{sc['true']:.3f}", normal=f"{sc['normal']:.3f}",
                         normal_floor=f"{sim['normal_floor']:.3f}" if label == "warpface" else "",
                         tangential=f"{sc['tangential']:.3f}", s=f"{s:.0f}" if s else "",
                         **({"notes": "; ".join(res.notes)} if label == "warpface" and res.notes else {})))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--set", choices=("tune", "holdout"), default="tune")
    ap.add_argument("--only", action="append", help="only this case (repeatable)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--tracker-args", default="", help="warpface usd options, e.g. '--no-head-motion'")
    ap.add_argument("--landmark-noise-mm", type=float, default=None,
                    help="every case's landmark noise instead of its own (0: the true landmark vertices)")
    ap.add_argument("--texture", type=float, default=None, metavar="CONTRAST",
                    help="give every case a skin texture of this luminance contrast, as per-point colours (0.1: "
                         "about +-15 %%; default: none)")
    a = ap.parse_args()
    import shlex

    from warpface.cli import _parser, build_settings
    from warpface.settings import PipelineSettings
    args = _parser().parse_args(["usd", "in", "out", "--device", a.device, *shlex.split(a.tracker_args)])
    settings = build_settings(PipelineSettings, vars(args)).track
    face = Face()
    rows = []
    for case in TUNE if a.set == "tune" else HOLDOUT:
        if a.only and case.name not in a.only:
            continue
        if a.landmark_noise_mm is not None:
            case = dataclasses.replace(case, landmark_noise_mm=a.landmark_noise_mm)
        if a.texture is not None:
            case = dataclasses.replace(case, texture=a.texture)
        rows += run(case, face, settings, a.device)
        table(rows[-3:], ["case", "method", "true", "normal", "normal_floor", "tangential", "s", "notes"])
        sys.stdout.flush()
    print(f"\n{a.set} cases, options {a.tracker_args or '(defaults)'}")
    table(rows, ["case", "method", "true", "normal", "normal_floor", "tangential", "s", "notes"])


if __name__ == "__main__":
    main()
