"""Key points from images, measured on ICT renders (../shared/data/ict-face) with known landmark vertices.

    python benchmarks/bench_landmarks.py [--faces 3] [--frames 8] [--backend dlib]

For each face (a random identity with an expression sequence), the virtual scanner makes a 3-camera capture with
images; the detector finds 68 landmarks per image; they are lifted onto each frame's scan. Reported: the 2-D error of
the inner 51 points in the frontal view (px), and the lifted 3-D error against the true landmark vertices (mm), for
each lifting variant, plus the jitter before and after Lucas-Kanade refinement.
"""
import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import table  # noqa: E402

from warpface.calibration import fit_calibration, save_calibration  # noqa: E402
from warpface.cameras import View  # noqa: E402
from warpface.capture import Capture  # noqa: E402
from warpface.detection import _jitter, detect_keypoints  # noqa: E402
from warpface.detectors import make_detector
from warpface.geometry import Topology  # noqa: E402
from warpface.ibug import INNER as INNER_51  # noqa: E402
from warpface.scanviews import scan_views  # noqa: E402
from warpface.settings import LandmarkSettings, LiftSettings, ScannerSettings  # noqa: E402
from warpface.synth import synthesize  # noqa: E402

# every landmark is scored, the jaw contour and the inner lip too (tracking leaves both out)
ALL_68 = dict(contour=True, inner_lip=True)
NPZ = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "ict-face", "ict_face_light.npz")
SEQUENCES = [
    {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "cheekSquint_L": 0.5, "cheekSquint_R": 0.5},
    {"jawOpen": 0.6, "browInnerUp_L": 0.8, "browInnerUp_R": 0.8},
    {"mouthFunnel": 0.8, "eyeBlink_L": 1.0, "mouthLeft": 0.5},
]


class ICTFace:
    """The ICT model: face + eyeballs, shapes (T, V, 3) in cm, with the face area's triangles marked."""

    def __init__(self, path=NPZ):
        d = np.load(path)
        self.d = d
        self.names = [str(s) for s in d["expression_names"]]
        nf = len(d["neutral"])
        self.triangles = np.concatenate([Topology(d["face_vertex_counts"], d["face_vertex_indices"]).triangles(),
                                         Topology(d["eyes_face_vertex_counts"], d["eyes_face_vertex_indices"]).triangles() + nf])
        fe = int(d["face_vertex_end"])
        self.scan_triangles = np.zeros(len(self.triangles), bool)
        self.scan_triangles[: (self.triangles[:, 0] < nf).sum()] = (self.triangles[: (self.triangles[:, 0] < nf).sum()] < fe).all(1)
        self.landmarks = d["landmarks68"].astype(np.int64)

    def sequence(self, seed, frames, expressions):
        d = self.d
        rng = np.random.default_rng(seed)
        w = rng.normal(size=100)
        base = np.concatenate([d["neutral"] + np.tensordot(w, d["identity_deltas"], 1),
                               d["eyes_neutral"] + np.tensordot(w, d["eyes_identity_deltas"], 1)])
        amp = np.sin(np.linspace(0, np.pi, frames)) ** 2
        out = []
        for a in amp:
            e = sum(v * a * np.concatenate([d["expression_deltas"][self.names.index(k)],
                                            d["eyes_expression_deltas"][self.names.index(k)]])
                    for k, v in expressions.items() if k in self.names)
            out.append(base + e)
        return np.stack(out).astype(np.float32)


def scan_face(face, seed, frames, expressions, points, device, scanner_seed):
    """A synthetic 3-camera capture of one ICT face, framed on its landmarks as a face rig would be."""
    from warpface.cameras import camera_rig
    V = face.sequence(seed, frames, expressions)
    lm = V[0][face.landmarks]
    centre, radius = 0.5 * (lm.min(0) + lm.max(0)), 0.5 * float(np.linalg.norm(np.ptp(lm, 0)[:2]))
    cams = camera_rig(centre, radius, 60.0, image_size=(512, 512), fill=0.8)
    syn = synthesize(V, face.triangles, settings=ScannerSettings(points=points, seed=scanner_seed), mm_per_unit=10.0,
                     device=device, scan_triangles=face.scan_triangles, landmark_vertices=face.landmarks, cameras=cams)
    views = [View(name=c[0].name, prim="", cameras=c, images=[None] * frames, image_arrays=im)
             for c, im in zip(syn.cameras, syn.images)]
    return syn, views


def capture_of(syn, views, name, source="images", device="cpu"):
    """A capture of the synthetic scan; source 'scan' swaps the camera images for renders of the scan itself."""
    cap = Capture(path=name, scan_prim="/Capture/scan", keypoints_prim="", times=syn.times, scans=syn.scans,
                  keypoints=None, keypoint_ids=None, meters_per_unit=0.01, views=views)
    if source == "scan":
        cap.views = scan_views(cap, device=device)
    return cap


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--faces", type=int, default=3, help="test identities")
    ap.add_argument("--train-faces", type=int, default=5, help="identities (disjoint) that fit the calibration")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--backend", default=None)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--save-calibration", metavar="FILE.json")
    ap.add_argument("--views", choices=("images", "scan"), default="images",
                    help="detect in the scanner's mesh renders (default) or in renders of the scan points")
    a = ap.parse_args()
    face = ICTFace()
    det = make_detector(a.backend)
    # the calibration is fitted on identities that are never tested
    lifted, wanted = [], []
    for f in range(a.train_faces):
        syn, views = scan_face(face, 300 + f, a.frames, SEQUENCES[f % len(SEQUENCES)], a.points, a.device, 50 + f)
        cap = capture_of(syn, views, f"train-{f}", a.views, a.device)
        cap, _ = detect_keypoints(cap, LandmarkSettings(**ALL_68), device=a.device, detector=det)
        lifted.append(cap.keypoints.astype(np.float64))
        wanted.append(syn.landmarks.astype(np.float64))
    calib = fit_calibration(np.concatenate(lifted), np.concatenate(wanted)) if lifted else None
    calib_path = a.save_calibration or os.path.join(tempfile.mkdtemp(), "calibration.json")
    if calib is not None:
        save_calibration(calib_path, calib, {"detector": det.name, "source": "ICT renders, bench_landmarks.py",
                                             "train_faces": a.train_faces})
    variants = [("triangulate, despike", LandmarkSettings(**ALL_68)),
                ("triangulate, no despike", LandmarkSettings(**ALL_68, despike_mm=0.0)),
                ("triangulate, flow", LandmarkSettings(**ALL_68, optical_flow=True)),
                ("mean of views", LandmarkSettings(**ALL_68, lift=LiftSettings(combine="mean"))),
                ("best view", LandmarkSettings(**ALL_68, lift=LiftSettings(combine="best")))]
    if calib is not None:
        variants.append(("triangulate, despike, calibrated", LandmarkSettings(**ALL_68, calibration=calib_path)))
    rows, pooled = [], {}
    for f in range(a.faces):
        t0 = time.perf_counter()
        syn, views = scan_face(face, 200 + f, a.frames, SEQUENCES[f % len(SEQUENCES)], a.points, a.device, f)
        t_scan = time.perf_counter() - t0
        truth = syn.landmarks.astype(np.float64)
        front = len(views) // 2
        rendered = None
        for label, st in variants:
            cap = capture_of(syn, views, f"ict-{f}", "images")
            if a.views == "scan":
                rendered = rendered or scan_views(cap, device=a.device)
                cap.views = rendered
            t0 = time.perf_counter()
            cap, rep = detect_keypoints(cap, st, device=a.device, detector=det)
            secs = time.perf_counter() - t0
            uv = np.stack([cap.views[front].cameras[t].project(truth[t])[0] for t in range(a.frames)])
            e2 = np.linalg.norm(rep.pixels[front] - uv, axis=-1)[:, INNER_51]
            e3 = np.linalg.norm(cap.keypoints - truth, axis=-1) * 10.0
            inner = e3[:, INNER_51]
            pooled.setdefault(label, []).append(inner.ravel())
            rows.append({"face": f, "variant": label, "2d px (front, inner51)": f"{np.nanmedian(e2):.2f}",
                         "3d median mm (inner51)": f"{np.nanmedian(inner):.2f}",
                         "3d p90 mm": f"{np.nanpercentile(inner, 90):.2f}",
                         "3d median mm (jaw)": f"{np.nanmedian(e3[:, :17]):.2f}",
                         "missing": int((~np.isfinite(inner)).sum()),
                         "jitter px raw/flow": f"{rep.jitter_px[0]:.2f}/{rep.jitter_px[1]:.2f}",
                         "jitter mm (truth)": f"{rep.jitter_mm:.2f} ({_jitter(truth) * 10.0:.2f})",
                         "s": f"{secs:.1f}", "scan s": f"{t_scan:.1f}"})
            print(rows[-1], flush=True)
    if not rows:        # --faces 0: only the calibration was wanted
        det.close()
        print(f"calibration written to {calib_path}")
        return
    print()
    table(rows, list(rows[0].keys()))
    print()
    by = {}
    for r in rows:
        by.setdefault(r["variant"], []).append(float(r["3d median mm (inner51)"]))
    det.close()
    summary = [{"variant": k, "3d median mm (inner51, all faces and frames)": f"{np.nanmedian(np.concatenate(pooled[k])):.2f}",
                "worst face": f"{max(v):.2f}"} for k, v in by.items()]
    table(summary, list(summary[0].keys()))


if __name__ == "__main__":
    main()
