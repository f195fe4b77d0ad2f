"""Landmarks from images of a real scan: menpo's 3dMD scan of 'james' (../shared/data/menpo), rendered with its own
texture from three calibrated views, detected with dlib (or --backend) and lifted onto points sampled on the scan, against the
scan's own 68 3-D landmarks.

    python benchmarks/bench_real_lift.py [--views-deg 25] [--size 640] [--lift triangulate|mean|best]
                                         [--backend dlib|mediapipe]

james.ljson groups its landmarks chin 0-16, one eye 17-22, the other 23-28, one brow 29-33, the nose 34-42, the
other brow 43-47, the mouth 48-67 (not the iBUG order): within each group the points are matched to the iBUG ones
by nearest position (an assignment), so the figures measure placement, not the files' numbering.
"""
import argparse
import json
import os
import sys

import cv2
import numpy as np
import trimesh
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

sys.path.insert(0, os.path.dirname(__file__))
from _common import table  # noqa: E402

from warpface.cameras import View, camera_rig  # noqa: E402
from warpface.capture import Capture  # noqa: E402
from warpface.detection import detect_keypoints  # noqa: E402
from warpface.render import MeshCaster, shade, texture_albedo  # noqa: E402
from warpface.settings import LIFT_COMBINE, LandmarkSettings, LiftSettings  # noqa: E402

MENPO = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "menpo")
GROUPS = {"jaw": (range(0, 17), [range(0, 17)]), "brows": (range(17, 27), [range(29, 34), range(43, 48)]),
          "nose": (range(27, 36), [range(34, 43)]), "eyes": (range(36, 48), [range(17, 23), range(23, 29)]),
          "mouth": (range(48, 68), [range(48, 68)])}


def lift_errors(menpo: str = MENPO, *, views_deg: float = 25.0, size: int = 640, combine: str | None = None,
                backend: str = "dlib", device: str = "cpu") -> tuple[np.ndarray, int, int]:
    """The scan of james rendered with its texture from three views (-views_deg, 0, +views_deg, size x size px),
    the 68 of ``backend`` (a warpface.detectors name) detected in each and lifted onto 80k points of the scan:
    (error (68,) mm of each lifted landmark against james.ljson's, in iBUG order, NaN where none was lifted; the
    views where a face was found; the views).
    """
    mesh = trimesh.load(os.path.join(menpo, "james.obj"), process=False, force="mesh")   # UVs per (split) vertex
    V, F, UV = np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.visual.uv)
    tex = cv2.imread(os.path.join(menpo, "james.jpg"), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0
    L = np.array(json.load(open(os.path.join(menpo, "james.ljson")))["groups"]["LJSON"]["landmarks"]["points"])
    # the face's frame from the scan itself: up from the mouth to the eyes, forward along its normals there
    up = 0.5 * (L[17:23].mean(0) + L[23:29].mean(0)) - L[48:68].mean(0)
    up /= np.linalg.norm(up)
    _, j = cKDTree(V).query(L[17:68])
    fwd = mesh.vertex_normals[j].mean(0)
    fwd -= up * (fwd @ up)
    fwd /= np.linalg.norm(fwd)
    centre, radius = L[34:43].mean(0), 0.65 * np.linalg.norm(L[16] - L[0])
    cams = camera_rig(centre, radius, 6 * radius, yaws_deg=(-views_deg, 0.0, views_deg),
                      image_size=(size, size), up=up, forward=fwd)
    caster = MeshCaster(V.astype(np.float32), F, device=device)
    images = []
    for c in cams:
        h = caster.cast(c)
        images.append(shade(h, albedo=texture_albedo(h, UV, F, tex), ambient=0.35))
    rng = np.random.default_rng(0)
    area = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    tri = rng.choice(len(F), 80_000, p=area / area.sum())
    r1, r2 = rng.random(80_000), rng.random(80_000)
    s = np.sqrt(r1)
    P = (1 - s)[:, None] * V[F[tri, 0]] + (s * (1 - r2))[:, None] * V[F[tri, 1]] + (s * r2)[:, None] * V[F[tri, 2]]
    views = [View(name=c.name, prim="", cameras=[c], images=[None], image_arrays=[im]) for c, im in zip(cams, images)]
    cap = Capture(path="james", scan_prim="", keypoints_prim="", times=np.zeros(1), scans=[P.astype(np.float32)],
                  keypoints=None, keypoint_ids=None, views=views, meters_per_unit=0.001)
    lift = LiftSettings() if combine is None else LiftSettings(combine=combine)
    out, rep = detect_keypoints(cap, LandmarkSettings(backend=backend, contour=True, inner_lip=True, lift=lift),
                                device=device)
    K = out.keypoints[0].astype(np.float64)
    order = np.zeros(68, int)
    for dst, srcs in GROUPS.values():
        dst, src = np.array(list(dst)), np.concatenate([np.array(list(r)) for r in srcs])
        r, c = linear_sum_assignment(np.nan_to_num(np.linalg.norm(K[dst][:, None] - L[src][None], axis=-1), nan=1e6))
        order[dst[r]] = src[c]
    return np.linalg.norm(K - L[order], axis=1), int(rep.detected.sum()), len(cams)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views-deg", type=float, default=25.0, help="yaw of the outer cameras")
    ap.add_argument("--size", type=int, default=640)
    ap.add_argument("--backend", default="dlib", help="the landmark detector (dlib, mediapipe, opencv-lbf:PATH)")
    ap.add_argument("--lift", choices=LIFT_COMBINE, default=LiftSettings().combine, help="how the views combine")
    a = ap.parse_args()
    e, found, views = lift_errors(views_deg=a.views_deg, size=a.size, combine=a.lift, backend=a.backend)
    rows = [dict(landmarks=name, median_mm=f"{np.nanmedian(e[list(dst)]):.2f}") for name, (dst, _) in GROUPS.items()]
    rows += [dict(landmarks="inner 51", median_mm=f"{np.nanmedian(e[17:]):.2f}"),
             dict(landmarks="all 68", median_mm=f"{np.nanmedian(e):.2f}")]
    print(f"james (3dMD scan, {views} textured views, {a.size} px), {a.backend}, faces found in {found} of {views} "
          f"views; lifted against james.ljson")
    table(rows, ["landmarks", "median_mm"])


if __name__ == "__main__":
    main()
