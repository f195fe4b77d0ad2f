"""The ``warpface`` command line. Messages go to stderr; exit codes: 0 ok, 1 failed, 2 bad usage."""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time

from .errors import WarpfaceError

EPILOG_USD = """\
examples:
  warpface usd capture.usdc tracked.usdc
  warpface usd capture.usdc tracked.usdc --frames 0:40x2 --reference-frame 10
  warpface usd capture.usdc tracked.usda --iterations 0          # landmark-only RBF (paper section 4)
  warpface usd capture.usdc tracked.usdc --mode paper --kernel paper  # the paper's own RBF variant
  warpface usd capture.usdc tracked.usdc --report run.json --plot convergence.png
  warpface usd scanned.usdc tracked.usdc --landmarks dlib        # key points detected in the capture's images

The capture holds a PointBased scan (/Capture/scan) with time-sampled points and either a Points prim of key
points (/Capture/landmarks) or cameras with images (UsdGeomCamera + warpface:image), in which 68 landmarks are
detected and lifted onto each frame's scan; see docs/usd-contract.md. The output holds /Tracked/face (the reference
frame's points in every frame, with primvars:trackingError and an error heat map in displayColor) and
/Tracked/keypoints, with provenance in customLayerData. Lengths given in mm are converted with the
capture's metersPerUnit.
"""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.print_usage(sys.stderr)
        print(f"warpface: usage error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _smoothing_arg(text: str):
    """'auto' or a number of frames >= 0 (argparse type of --keypoint-smoothing)."""
    if text == "auto":
        return text
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a number of frames, got {text!r}") from None
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"expected a number of frames >= 0, got {text!r}")
    return v


def _parser() -> argparse.ArgumentParser:
    from .settings import RBF_KERNELS, RBF_MODES, InsertionSettings, RBFSettings, TrackSettings
    r, i = RBFSettings(), InsertionSettings()
    gm = i.gmm
    p = _Parser(prog="warpface", description="Track 4D face captures and transfer their motion (NVIDIA Warp + OpenUSD).")
    p.add_argument("--version", action="store_true", help="print the version and exit")
    sub = p.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")

    u = sub.add_parser("usd", help="track a capture into a time-sampled point cache",
                       description="Track a time-sampled USD capture: the reference frame's points follow the face "
                                   "through every frame.", epilog=EPILOG_USD, formatter_class=argparse.RawDescriptionHelpFormatter)
    u.add_argument("input", metavar="IN", help="capture (.usd, .usdc, .usda)")
    u.add_argument("output", metavar="OUT", help="tracked result; .usdc unless the name ends in .usda")
    g = u.add_argument_group("frames and prims")
    g.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda when available)")
    g.add_argument("--frames", metavar="FRAMESPEC", help="time codes to track, e.g. 0:40x2 or 1,5,10:20 (default: all)")
    g.add_argument("--reference-frame", type=float, metavar="T", help="time code whose points are tracked (default: first)")
    g.add_argument("--frames-per-chunk", type=int, default=None, metavar="N",
                   help="stream long captures: keep only N frames' scans on the device at a time (default: all)")
    g.add_argument("--scan-prim", metavar="PATH", help="scan prim (default /Capture/scan, else the only animated PointBased prim)")
    g.add_argument("--keypoints-prim", metavar="PATH", help="key-points prim (default /Capture/landmarks)")
    g = u.add_argument_group("key points from images (when the capture has cameras instead of landmarks)")
    g.add_argument("--landmarks", metavar="BACKEND", help="detect the key points in the images even when a key-points "
                   "prim exists: dlib, mediapipe, opencv-lbf:PATH (default when needed: the first installed)")
    g.add_argument("--lift", choices=("triangulate", "mean", "best"), default="triangulate",
                   help="how views combine: triangulate the rays (default), average the per-view surface points, or "
                        "take the most confident view")
    g.add_argument("--contour", action="store_true", help="also track with the 17 jaw-contour landmarks (default: "
                   "left out; they mark the silhouette and slide over the skin)")
    g.add_argument("--no-flow", action="store_true", help="skip the Lucas-Kanade refinement of 2-D landmarks between frames")
    g.add_argument("--scan-views", type=int, default=0, metavar="N",
                   help="no images and no key points? detect the landmarks in N grey renders of the scan itself "
                        "(an arc of cameras in front of the face; see --face-forward)")
    g.add_argument("--face-forward", default="0,0,1", metavar="X,Y,Z",
                   help="the direction the face looks, for --scan-views (default 0,0,1)")
    g.add_argument("--landmark-calibration", metavar="FILE.json", help="per-landmark offsets from `warpface calibrate`, "
                   "mapping the detector's landmark definitions onto your template's")
    g = u.add_argument_group("RBF deformation (paper section 4)")
    g.add_argument("--kernel", choices=RBF_KERNELS, default=r.kernel, help=f"RBF kernel (default {r.kernel})")
    g.add_argument("--mode", choices=RBF_MODES, default=r.mode,
                   help="displacement: interpolate K^t-K^0 with an affine term; paper: absolute positions, no polynomial "
                        f"(default {r.mode})")
    g.add_argument("--smoothing", type=float, default=r.smoothing, help=f"RBF smoothing lambda (default {r.smoothing:g})")
    g.add_argument("--landmark-smoothing", type=float, default=r.landmark_smoothing, metavar="LAMBDA",
                   help="extra smoothing lambda at the landmarks only: the deformation approximates them, and the key "
                        f"points section 5 adds carry the detail (default {r.landmark_smoothing:g})")
    g.add_argument("--width-mm", type=float, default=None,
                   help="gaussian/paper kernel width (default: --width-factor x key-point spacing)")
    g.add_argument("--width-factor", type=float, default=r.width_factor, metavar="F",
                   help=f"gaussian/paper kernel width as a multiple of the median spacing of the key points at the "
                        f"reference frame; wider carries motion further from them (default {r.width_factor:g})")
    g.add_argument("--contour-width", type=float, default=r.contour_width, metavar="F",
                   help="kernel width at the jaw-contour landmarks (iBUG 0-16) as a multiple of the others': the "
                        f"jawbone carries the chin's underside and the neck; 1 = one width (default {r.contour_width:g})")
    g.add_argument("--brow-width", type=float, default=r.brow_width, metavar="F",
                   help="the same at the brows (iBUG 17-26), whose motion fades up the forehead "
                        f"(default {r.brow_width:g})")
    g.add_argument("--width", choices=("global", "local"), default=r.width,
                   help="one kernel width for every key point (global, default) or each its own from its local "
                        "spacing (local: narrow at the lips, wide on the forehead and neck)")
    g.add_argument("--lip-split-mm", type=float, default=r.lip_split_mm, metavar="MM",
                   help="let the lips part: distances across the mouth's slit (iBUG inner-lip landmarks 60-67) grow by "
                        f"up to twice MM, so touching lips need not move together; 0 = off; displacement mode only "
                        f"(default {r.lip_split_mm:g})")
    g.add_argument("--lip-reach-mm", type=float, default=r.lip_reach_mm, metavar="MM",
                   help=f"the lip split fades out over 2.5 x MM above and below the slit; along it, it tapers to 0 "
                        f"at the mouth corners (default {r.lip_reach_mm:g})")
    g.add_argument("--affine", action="store_true", help="add an affine term to displacement mode (default: off; the rigid "
                   "head motion carries points far from key points)")
    g.add_argument("--no-head-motion", action="store_true", help="skip the per-frame rigid head-motion estimate")
    g.add_argument("--head-motion-reach-mm", type=float, default=TrackSettings.head_motion_reach_mm, metavar="MM",
                   help="the head-motion fit weighs skin far from the landmarks most (1 - exp(-(d/MM)^2)): that is "
                        "the skin it moves, and a raised brow or an open jaw biases it less; 0 = equal weights "
                        f"(default {TrackSettings.head_motion_reach_mm:g})")
    g.add_argument("--head-motion-per-frame", action="store_true",
                   help="weigh the head-motion fit's samples frame by frame only (default: skin that moves with the "
                        "expression in any frame counts less in every frame)")
    g.add_argument("--no-surface-projection", action="store_true",
                   help="skip the final snap of tracked points onto the scan's tangent planes")
    g.add_argument("--keypoint-smoothing", type=_smoothing_arg, default="auto", metavar="FRAMES|auto",
                   help="sigma of the temporal low-pass over key-point trajectories, in frames; 0 = off (the paper); "
                        "auto = chosen per capture by cross-validation of the landmark tracks (default auto)")
    nb = TrackSettings().keypoint_smoothing_neighbours
    g.add_argument("--keypoint-smoothing-neighbours", type=int, default=nb, metavar="N",
                   help="with auto, each landmark gets its own sigma, cross-validated over itself and its nearest "
                        f"landmarks, N in all (still places wide, fast ones narrow); 0 = one sigma for all (default {nb})")
    g.add_argument("--keypoint-filter", choices=("average", "quadratic"), default="average",
                   help="the low-pass: a Gaussian moving average, or local quadratic fits, which keep fast motion's "
                        "peaks but estimate the reference frame less well (default average)")
    g.add_argument("--added-smoothing", type=float, default=None, metavar="FRAMES",
                   help="the same sigma for the key points added by section 5 (default: the landmarks', or with auto "
                        "their nearest landmark's, or their own cross-validated one where that is larger, as on "
                        "sparse scans)")
    g = u.add_argument_group("key-point insertion (paper section 5)")
    g.add_argument("--iterations", type=int, default=i.iterations, help=f"max insertion iterations; 0 = landmarks only (default {i.iterations})")
    g.add_argument("--tolerance", type=float, default=i.tolerance, help=f"stop below this relative improvement (default {i.tolerance:g})")
    g.add_argument("--candidates", type=int, default=i.candidates, help=f"candidates sampled per iteration (default {i.candidates})")
    g.add_argument("--radius-mm", type=float, default=i.radius_mm, help=f"neighbourhood radius R (default {i.radius_mm:g})")
    g.add_argument("--max-new", type=int, default=i.max_new, help=f"key points added per iteration at most (default {i.max_new})")
    g.add_argument("--selection", choices=("error", "random"), default=i.selection, help="candidate selection (default error)")
    g.add_argument("--no-temporal-filter", action="store_true", help="skip the temporal-consistency filter (5.3)")
    g.add_argument("--refine", choices=("gmm", "nearest"), default=i.refine, help="placement of new key points (default gmm)")
    g.add_argument("--no-prune", action="store_true", help="never drop existing key points")
    g.add_argument("--keep-landmarks", action="store_true", help="never prune the input landmarks (default: prunable, as "
                   "in the paper; pruned ones stay in the output with confidence 0)")
    g.add_argument("--error-metric", choices=("point", "plane"), default=i.error_metric, help="error field (default point)")
    g.add_argument("--seed", type=int, default=i.seed, help="random seed (default 0)")
    g = u.add_argument_group("GMM L2 placement of new key points (paper section 5.4)")
    g.add_argument("--patch-points", metavar="SRC[,TGT]", default=None,
                   help=f"points per registered patch at most: reference patch SRC, scan patch TGT (TGT defaults to "
                        f"4 x SRC; default {gm.source_cap},{gm.target_cap}). More place key points better and cost time")
    g.add_argument("--gmm-sigmas", metavar="S,S,...", default=",".join(f"{x:g}" for x in gm.sigmas),
                   help=f"coarse-to-fine Gaussian scales, as fractions of R (default {','.join(f'{x:g}' for x in gm.sigmas)})")
    g.add_argument("--gmm-iterations", type=int, default=gm.iterations, metavar="N",
                   help=f"majorise-minimise steps per scale (default {gm.iterations})")
    g.add_argument("--gmm-stiffness", type=float, default=gm.stiffness, metavar="MU",
                   help=f"prior that keeps sliding the geometry cannot see at its initial estimate; 0 = plain GMM L2 "
                        f"(default {gm.stiffness:g})")
    g.add_argument("--gmm-coarse", type=float, default=gm.coarse, metavar="F",
                   help="first register a patch F times R and start the R patch where it lands: a wider patch sees "
                        f"the shape under skin that slides, but bends less; 0 = one scale (default {gm.coarse:g})")
    g.add_argument("--min-inliers", type=float, default=gm.min_inliers, metavar="F",
                   help=f"reject a frame's placement when fewer than this share of the patch finds the scan "
                        f"(default {gm.min_inliers:g})")
    g = u.add_argument_group("output")
    g.add_argument("--layout", choices=("single", "per-frame-prims", "clips"), default="single",
                   help="single: one animated prim (default); per-frame-prims: a static prim per frame with animated "
                        "visibility (Maya's native importer); clips: per-frame layers in OUT_clips/ stitched with value clips")
    g.add_argument("--template", metavar="HEAD.usd", help="track this mesh instead of the scan points: its default prim "
                   "holds 'face' (a Mesh, with UVs if you like) and 'landmarks' (Points whose ids match the capture's "
                   "key points); it is fitted to the reference frame first")
    g.add_argument("--template-conform-mm", type=float, default=4.0, metavar="MM",
                   help="with --template: after carrying it, close the template's gap to each frame's scan along the "
                        "scan normals, from scan points within MM of a vertex, smoothed over the mesh; 0 = off "
                        "(default 4)")
    g.add_argument("--template-lips", choices=("mesh", "normals"), default="mesh",
                   help="with --template: which lip a vertex goes with where the lips touch. mesh: the nearer lip "
                        "along the template's surface (needs its iBUG landmarks 49-53 and 55-59), so the mesh does not "
                        "web across the open mouth (default); normals: its fitted normal, the earlier rule")
    g.add_argument("--include-scan", action="store_true", help="reference the input scan under /Tracked/scan, to "
                   "overlay it in a DCC")
    g.add_argument("--heatmap-max-mm", type=float, default=2.0, help="error at the red end of displayColor (default 2)")
    g.add_argument("--report", metavar="FILE.json", help="write the run summary and per-iteration table as JSON")
    g.add_argument("--plot", metavar="FILE.png", help="draw the convergence curve (needs matplotlib: pip install 'warpface[plot]')")
    g.add_argument("--quiet", "-q", action="store_true", help="no progress bars or summary")

    c = sub.add_parser("check", help="validate a file: UsdValidation plus the output-contract checks",
                       description="Run UsdValidation and the geometry checks of the warpface output contract.")
    c.add_argument("file", metavar="FILE")
    c.add_argument("--capture", action="store_true", help="only UsdValidation (for captures, not tracked results)")

    x = sub.add_parser("transfer", help="transfer a tracked motion onto another face",
                       description="Transfer the motion of a tracked result (from `warpface usd`) onto a target face. "
                                   "TARGET's default prim holds a static 'face' (Mesh or Points) and 'landmarks' (Points "
                                   "whose ids match the source's landmark key points).",
                       epilog="example:\n  warpface transfer tracked.usdc double.usda transferred.usdc --method displacement",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    x.add_argument("source", metavar="SOURCE", help="a tracked result of `warpface usd`")
    x.add_argument("target", metavar="TARGET", help="the face to animate")
    x.add_argument("output", metavar="OUT", help="result with /Transferred/face")
    x.add_argument("--method", choices=("displacement", "paper"), default="displacement",
                   help="displacement (default, measured best) or paper (section 6)")
    x.add_argument("--alpha", type=float, default=1.0, help="strength of the transferred motion (paper eq. 8; default 1)")
    x.add_argument("--correspondence", choices=("surface", "tracked", "landmarks"), default="surface",
                   help="how target points find their source points: 'surface' (default) landmark thin-plate map, "
                        "then the nearest source point facing the same way, refined by smooth non-rigid ICP; "
                        "'tracked' the source face tracked onto the target; 'landmarks' the map and plain nearest")
    x.add_argument("--head-motion", action="store_true", help="separate the source's rigid head motion and apply it to the target")
    x.add_argument("--device", default=None, help="cpu, cuda or cuda:N")
    x.add_argument("--quiet", "-q", action="store_true")

    y = sub.add_parser("synth", help="scan an animated mesh with a virtual multi-view rig (images, cameras, truth)",
                       description="Make a capture from an animated USD Mesh the way a multi-view scanner would: per-frame "
                                   "point clouds of the visible surface (Warp ray casting) with noise and outliers, a grey "
                                   "image from each camera, the cameras, and the ground-truth correspondence in "
                                   "OUT's stem + '.truth.npz'. Images go to OUT's stem + '_images/'.",
                       epilog="examples:\n  warpface synth performance.usdc capture.usdc --cameras 3 --points 100000\n"
                              "  warpface synth performance.usdc capture.usdc --write-landmarks   # also /Capture/landmarks"
                              "\n  warpface usd capture.usdc tracked.usdc                          # detects landmarks",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    y.add_argument("input", metavar="IN", help="USD with a Mesh whose points are time-sampled")
    y.add_argument("output", metavar="OUT", help="capture to write (.usdc, .usd or .usda)")
    y.add_argument("--mesh-prim", metavar="PATH", help="the animated mesh (default: the only one)")
    y.add_argument("--frames", metavar="FRAMESPEC", help="time codes to scan (default: all)")
    y.add_argument("--cameras", type=int, default=3, help="cameras on an arc in front of the face (default 3)")
    y.add_argument("--spread-deg", type=float, default=35.0, help="yaw of the outer cameras (default 35)")
    y.add_argument("--distance-mm", type=float, default=600.0, help="camera distance from the face (default 600)")
    y.add_argument("--image-size", default="512x512", metavar="WxH", help="image size in pixels (default 512x512)")
    y.add_argument("--points", type=int, default=100_000, help="scan points per frame (default 100000)")
    y.add_argument("--noise-mm", type=float, default=0.1, help="depth noise sigma (default 0.1)")
    y.add_argument("--outliers", type=float, default=0.002, help="fraction of stray points (default 0.002)")
    y.add_argument("--forward", default="0,0,1", metavar="X,Y,Z", help="the direction the face looks (default 0,0,1)")
    y.add_argument("--write-landmarks", action="store_true", help="also write /Capture/landmarks from the mesh's "
                   "warpface:landmarkVertices (the true positions, for comparison)")
    y.add_argument("--seed", type=int, default=0)
    y.add_argument("--device", default=None, help="cpu, cuda or cuda:N")
    y.add_argument("--quiet", "-q", action="store_true")

    r = sub.add_parser("report", help="an HTML report of a tracked result: convergence, per-frame error, heat maps",
                       description="Write one HTML page with PNGs beside it (in REPORT-stem_files/): the convergence "
                                   "curve, per-frame error statistics, error heat-map renders of chosen frames (ray cast "
                                   "with Warp) and the key points over the reference face.",
                       epilog="example:\n  warpface report tracked.usdc -o report.html --frames 0,12,24",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("input", metavar="TRACKED", help="a result of `warpface usd`")
    r.add_argument("-o", "--output", required=True, metavar="REPORT.html")
    r.add_argument("--frames", metavar="FRAMESPEC", help="time codes to render (default: reference, median and worst)")
    r.add_argument("--size", type=int, default=640, help="render size in pixels (default 640)")
    r.add_argument("--heatmap-max-mm", type=float, default=2.0, help="error at the red end (default 2)")
    r.add_argument("--face-forward", default="0,0,1", metavar="X,Y,Z", help="the direction the face looks (default 0,0,1)")
    r.add_argument("--device", default=None, help="cpu, cuda or cuda:N")
    r.add_argument("--quiet", "-q", action="store_true")

    k = sub.add_parser("calibrate", help="fit per-landmark offsets from a detector's landmarks to the ones you want",
                       description="Detect landmarks in a capture's images and fit the per-landmark offsets (in a "
                                   "face-aligned frame) that carry them onto the capture's own key points, which must "
                                   "be the 68 iBUG landmarks as you define them (ids 0-67). Use a capture of your "
                                   "template or rig with known landmarks, e.g. from `warpface synth --write-landmarks`; "
                                   "pass the result to `warpface usd --landmark-calibration`.",
                       epilog="example:\n  warpface synth head_rom.usdc calib_capture.usdc --write-landmarks\n"
                              "  warpface calibrate calib_capture.usdc dlib_to_head.json --landmarks dlib\n"
                              "  warpface usd shoot.usdc tracked.usdc --landmark-calibration dlib_to_head.json",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    k.add_argument("input", metavar="CAPTURE", help="a capture with cameras, images and its wanted landmarks")
    k.add_argument("output", metavar="OUT.json")
    k.add_argument("--landmarks", metavar="BACKEND", help="dlib, mediapipe or opencv-lbf:PATH (default: first installed)")
    k.add_argument("--lift", choices=("triangulate", "mean", "best"), default="triangulate")
    k.add_argument("--frames", metavar="FRAMESPEC")
    k.add_argument("--device", default=None)
    k.add_argument("--quiet", "-q", action="store_true")

    n = sub.add_parser("info", help="summarise what a USD file holds")
    n.add_argument("file", metavar="FILE")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = _parser()
    args = parser.parse_args(argv)
    if args.version:
        from . import __version__
        print(__version__)
        return 0
    if not args.command:
        parser.print_help(sys.stderr)
        return 2
    try:
        return {"usd": _cmd_usd, "check": _cmd_check, "info": _cmd_info, "transfer": _cmd_transfer,
                "synth": _cmd_synth, "report": _cmd_report, "calibrate": _cmd_calibrate}[args.command](args, argv)
    except WarpfaceError as e:
        print(f"warpface: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("warpface: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - a pipeline tool reports, it does not dump tracebacks
        if os.environ.get("WARPFACE_DEBUG"):
            raise
        print(f"warpface: internal error: {type(e).__name__}: {e} (set WARPFACE_DEBUG=1 for a traceback)", file=sys.stderr)
        return 1


def _floats(text: str, flag: str) -> tuple:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"{flag} takes comma-separated numbers, got {text!r}") from None


def _patch_points(text: str | None):
    """--patch-points SRC[,TGT] -> RefineSettings keywords (none: the defaults)."""
    if text is None:
        return {}
    parts = text.split(",")
    try:
        if len(parts) > 2:
            raise ValueError
        src = int(parts[0])
        tgt = int(parts[1]) if len(parts) == 2 else 4 * src
    except ValueError:
        raise ValueError(f"--patch-points takes SRC or SRC,TGT (whole numbers), got {text!r}") from None
    return dict(source_cap=src, target_cap=tgt)


def _cmd_usd(args, argv) -> int:
    from . import __version__
    from .progress import Reporter
    from .settings import InsertionSettings, RBFSettings, RefineSettings, TrackSettings
    from .track import track, vertex_normals
    from .usd import read_capture, write_tracked
    from .usd.stage import check_output_path

    report = Reporter(args.quiet)
    try:
        gmm = RefineSettings(sigmas=_floats(args.gmm_sigmas, "--gmm-sigmas"), iterations=args.gmm_iterations,
                             stiffness=args.gmm_stiffness, min_inliers=args.min_inliers, coarse=args.gmm_coarse,
                             **_patch_points(args.patch_points))
        settings = TrackSettings(
            device=args.device, frames=args.frames, reference_frame=args.reference_frame,
            rbf=RBFSettings(kernel=args.kernel, mode=args.mode, smoothing=args.smoothing, width_mm=args.width_mm,
                            width_factor=args.width_factor, contour_width=args.contour_width,
                            brow_width=args.brow_width,
                            affine=args.affine, width=args.width, lip_split_mm=args.lip_split_mm,
                            lip_reach_mm=args.lip_reach_mm, landmark_smoothing=args.landmark_smoothing),
            head_motion=not args.no_head_motion, head_motion_reach_mm=args.head_motion_reach_mm,
            head_motion_shared=not args.head_motion_per_frame,
            keypoint_smoothing_frames=args.keypoint_smoothing,
            keypoint_smoothing_neighbours=args.keypoint_smoothing_neighbours,
            added_smoothing_frames=args.added_smoothing, keypoint_filter=args.keypoint_filter,
            template_conform_mm=args.template_conform_mm, template_lips=args.template_lips,
            surface_projection=not args.no_surface_projection,
            insertion=InsertionSettings(iterations=args.iterations, tolerance=args.tolerance, candidates=args.candidates,
                                        radius_mm=args.radius_mm, max_new=args.max_new, selection=args.selection,
                                        temporal_filter=not args.no_temporal_filter, refine=args.refine,
                                        prune=not args.no_prune, keep_landmarks=args.keep_landmarks,
                                        error_metric=args.error_metric, gmm=gmm, seed=args.seed),
            heatmap_max_mm=args.heatmap_max_mm, frames_per_chunk=args.frames_per_chunk)
    except ValueError as e:
        print(f"warpface: usage error: {e}", file=sys.stderr)
        return 2
    try:
        if args.scan_views < 0:
            raise ValueError
        fwd = _xyz(args.face_forward)
    except ValueError:
        print("warpface: usage error: --scan-views takes N >= 0 and --face-forward X,Y,Z", file=sys.stderr)
        return 2
    if args.frames:
        from .frames import parse_frame_spec
        try:
            parse_frame_spec(args.frames)
        except ValueError as e:
            print(f"warpface: usage error: --frames: {e}", file=sys.stderr)
            return 2
    check_output_path(args.output, args.input, *([args.template] if args.template else []))
    t0 = time.perf_counter()
    with report.bar(1, "reading capture") as bar:
        cap = read_capture(args.input, scan_prim=args.scan_prim, keypoints_prim=args.keypoints_prim,
                           frames=args.frames, reference_frame=args.reference_frame,
                           detect=bool(args.landmarks) and not args.scan_views, scan_only=args.scan_views > 0)
        bar.update()
    for w in cap.warnings:
        report.warn(w)
    landmark_summary = None
    if cap.keypoints is None:
        from .device import resolve_device
        from .landmarks import LandmarkSettings, detect_keypoints, load_calibration
        from .lift import LiftSettings
        n_warn = len(cap.warnings)
        if args.scan_views > 0:
            from .landmarks import scan_views
            with report.bar(1, "rendering the scan") as bar:
                cap.views = scan_views(cap, cameras=args.scan_views, forward=fwd, device=resolve_device(args.device))
                bar.update()
        ls = LandmarkSettings(backend=args.landmarks, optical_flow=not args.no_flow, lift=LiftSettings(combine=args.lift),
                              contour=args.contour,
                              calibration=load_calibration(args.landmark_calibration) if args.landmark_calibration else None)
        lrep = detect_keypoints(cap, ls, device=resolve_device(args.device), report=report)
        for w in cap.warnings[n_warn:]:
            report.warn(w)
        landmark_summary = lrep.summary()
        report.info(f"warpface: {landmark_summary}")
    t_read = time.perf_counter() - t0
    if args.template:
        from .template import track_template
        from .usd import read_target
        tmpl = read_target(args.template)
        scale = tmpl["meters_per_unit"] / cap.meters_per_unit
        if abs(scale - 1.0) > 1e-9:
            tmpl["points"], tmpl["landmarks"] = tmpl["points"] * scale, tmpl["landmarks"] * scale
        result, _ = track_template(cap, tmpl, settings, quiet=args.quiet)
    else:
        result = track(cap, settings, quiet=args.quiet)
    t1 = time.perf_counter()
    command = "warpface " + " ".join(shlex.quote(a) for a in argv)
    with report.bar(1, "writing point cache") as bar:
        normals = vertex_normals(result.points, result.topology.triangles(), device=result.device) if result.topology else None
        write_tracked(args.output, result, cap, command=command, version=__version__,
                      heatmap_max=args.heatmap_max_mm / cap.mm_per_unit, normals=normals,
                      extra={"device": result.device, "input": os.path.abspath(args.input),
                             "referenceTime": repr(float(cap.times[cap.reference])),
                             "keypointsSource": cap.keypoints_prim,
                             **({"landmarks": landmark_summary} if landmark_summary else {}),
                             **({"template": os.path.abspath(args.template)} if args.template else {})},
                      layout=args.layout, include_scan=args.include_scan)
        bar.update()
    t_write = time.perf_counter() - t1
    from .device import peak_device_bytes
    last = result.iterations[-1] if not result.iterations[-1].get("rejected") else result.iterations[-2]
    summary = dict(input=args.input, output=args.output, frames=int(cap.frames), points=int(result.points.shape[1]),
                   keypoints=int(result.keypoints.shape[1]),
                   added=int(sum(o == "added" for o in result.keypoint_origin)),
                   mean_mm=last["mean_mm"], rmse_mm=last["rmse_mm"], device=result.device,
                   seconds=round(time.perf_counter() - t0, 2), read_seconds=round(t_read, 2),
                   track_seconds=round(result.seconds, 2), write_seconds=round(t_write, 2),
                   peak_device_bytes=peak_device_bytes(result.device),
                   iterations=result.iterations, warnings=cap.warnings, landmarks=landmark_summary)
    if not args.quiet:
        print(f"warpface: {summary['frames']} frames, {summary['points']} points, {summary['keypoints']} key points "
              f"({summary['added']} added), error mean {summary['mean_mm']:.3f} mm rmse {summary['rmse_mm']:.3f} mm, "
              f"{summary['seconds']:.1f} s on {result.device} -> {args.output}", file=sys.stderr)
    if args.report:
        _atomic_text(args.report, json.dumps(summary, indent=2))
    if args.plot:
        from .plots import convergence_plot
        convergence_plot(result.iterations, args.plot)
    return 0


def _xyz(text: str) -> tuple:
    """'X,Y,Z' -> a 3-tuple of floats; ValueError otherwise."""
    v = tuple(float(x) for x in text.split(","))
    if len(v) != 3:
        raise ValueError(text)
    return v


def _atomic_text(path: str, text: str):
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _cmd_check(args, argv) -> int:
    from .usd import check_file
    problems = check_file(args.file, tracked=not args.capture)
    for p in problems:
        print(f"{args.file}: {p}", file=sys.stderr)
    if problems:
        print(f"warpface: check failed: {len(problems)} problem(s) in {args.file}", file=sys.stderr)
        return 1
    print(f"{args.file}: ok", file=sys.stderr)
    return 0


def _cmd_transfer(args, argv) -> int:
    from . import transfer
    from .retarget import TransferSettings
    try:
        s = TransferSettings(method=args.method, alpha=args.alpha, head_motion=args.head_motion,
                             remove_head_motion=args.head_motion, correspondence=args.correspondence,
                             device=args.device)
    except ValueError as e:
        print(f"warpface: usage error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    times, pts = transfer(args.source, args.target, args.output, s, quiet=args.quiet,
                          command="warpface " + " ".join(shlex.quote(a) for a in argv))
    if not args.quiet:
        print(f"warpface: {len(times)} frames, {pts.shape[1]} target points, method {args.method}, "
              f"{time.perf_counter() - t0:.1f} s -> {args.output}", file=sys.stderr)
    return 0


def _cmd_synth(args, argv) -> int:
    import numpy as np
    from . import __version__
    from .capture import Topology
    from .device import resolve_device
    from .synth import ScannerSettings, synthesize
    from .usd.stage import check_output_path
    from .usd.synthetic import read_animated_mesh, write_synthetic
    try:
        w, h = (int(v) for v in args.image_size.lower().split("x"))
        fwd = _xyz(args.forward)
        if w < 16 or h < 16:
            raise ValueError
        st = ScannerSettings(cameras=args.cameras, spread_deg=args.spread_deg, distance_mm=args.distance_mm,
                             image_size=(w, h), points=args.points, noise_mm=args.noise_mm, outliers=args.outliers,
                             forward=fwd, seed=args.seed)
    except ValueError:
        print("warpface: usage error: --image-size takes WxH (at least 16x16) and --forward X,Y,Z", file=sys.stderr)
        return 2
    if args.cameras < 1 or args.points < 1:
        print("warpface: usage error: --cameras and --points must be positive", file=sys.stderr)
        return 2
    check_output_path(args.output, args.input)
    m = read_animated_mesh(args.input, mesh_prim=args.mesh_prim, frames=args.frames)
    if args.write_landmarks and m["landmark_vertices"] is None:
        raise WarpfaceError(f"{args.input}: --write-landmarks needs warpface:landmarkVertices (int[]) on {m['prim']}")
    tris = Topology(m["counts"], m["indices"]).triangles()
    mmu = m["meters_per_unit"] * 1000.0
    syn = synthesize(m["vertices"], tris, m["times"], settings=st, mm_per_unit=mmu,
                     device=resolve_device(args.device), landmark_vertices=m["landmark_vertices"], quiet=args.quiet)
    import dataclasses
    prov = {"version": __version__, "command": "warpface " + " ".join(shlex.quote(a) for a in argv),
            "input": os.path.abspath(args.input), "scanner": json.dumps(dataclasses.asdict(st))}
    extra = write_synthetic(args.output, syn, triangles=tris, vertices=m["vertices"], meters_per_unit=m["meters_per_unit"],
                            up_axis=m["up_axis"], fps=m["fps"], tcps=m["tcps"], provenance=prov,
                            write_landmarks=args.write_landmarks, landmark_vertices=m["landmark_vertices"])
    if not args.quiet:
        n = int(np.mean([len(s) for s in syn.scans]))
        print(f"warpface: {len(syn.times)} frames, {len(syn.cameras)} cameras, ~{n} points per frame -> {args.output} "
              f"(images in {extra['images']}, truth in {extra['truth']})", file=sys.stderr)
    return 0


def _cmd_report(args, argv) -> int:
    import numpy as np
    from .device import resolve_device
    from .frames import select_times
    from .report import write_report
    from .usd import read_tracked
    try:
        fwd = _xyz(args.face_forward)
        if args.size < 32:
            raise ValueError
    except ValueError:
        print("warpface: usage error: --face-forward takes X,Y,Z and --size at least 32", file=sys.stderr)
        return 2
    if not args.output.lower().endswith((".html", ".htm")):
        print("warpface: usage error: -o must name an .html file", file=sys.stderr)
        return 2
    if os.path.abspath(args.output) == os.path.abspath(args.input):
        raise WarpfaceError(f"{args.output}: is the input file; refusing to overwrite it")
    tr = read_tracked(args.input)
    frames = None
    if args.frames:
        try:
            frames = select_times(tr["times"], args.frames)
        except ValueError as e:
            print(f"warpface: usage error: --frames: {e}", file=sys.stderr)
            return 2
        if len(frames) == 0:
            raise WarpfaceError(f"{args.input}: --frames {args.frames} selects none of its time codes")
    out = write_report(tr, args.output, frames=None if frames is None else np.asarray(frames), size=args.size,
                       heatmap_max_mm=args.heatmap_max_mm, forward=fwd, device=resolve_device(args.device),
                       source=os.path.abspath(args.input))
    if not args.quiet:
        print(f"warpface: report with {len(out['images'])} images -> {args.output}", file=sys.stderr)
    return 0


def _cmd_calibrate(args, argv) -> int:
    import numpy as np
    from . import __version__
    from .device import resolve_device
    from .landmarks import LandmarkSettings, detect_keypoints, fit_calibration, save_calibration
    from .lift import LiftSettings
    from .progress import Reporter
    from .usd import read_capture
    if not args.output.lower().endswith(".json"):
        print("warpface: usage error: OUT must be a .json file", file=sys.stderr)
        return 2
    if os.path.abspath(args.output) == os.path.abspath(args.input):
        raise WarpfaceError(f"{args.output}: is the input file; refusing to overwrite it")
    wanted_cap = read_capture(args.input, frames=args.frames)
    if wanted_cap.keypoints is None:
        raise WarpfaceError(f"{args.input}: no key-points prim at {wanted_cap.keypoints_prim}; calibration needs the "
                            f"wanted landmarks beside the images (warpface synth --write-landmarks writes them)")
    ids = [int(i) for i in wanted_cap.keypoint_ids]
    if not set(range(17, 68)) <= set(ids):
        raise WarpfaceError(f"{args.input}: {wanted_cap.keypoints_prim} must hold the iBUG landmarks (ids 0-67, at "
                            f"least 17-67), found ids {min(ids)}-{max(ids)} ({len(ids)} points)")
    wanted = np.full((wanted_cap.frames, 68, 3), np.nan)
    for c, i in enumerate(ids):
        if 0 <= i < 68:
            wanted[:, i] = wanted_cap.keypoints[:, c]
    cap = read_capture(args.input, frames=args.frames, detect=True)
    report = Reporter(args.quiet)
    ls = LandmarkSettings(backend=args.landmarks, lift=LiftSettings(combine=args.lift), contour=True)
    rep = detect_keypoints(cap, ls, device=resolve_device(args.device), report=report)
    for w in rep.warnings:
        report.warn(w)
    try:
        off = fit_calibration(cap.keypoints.astype(np.float64), wanted)
    except ValueError as e:
        raise WarpfaceError(f"{args.input}: {e}") from None
    before = np.nanmedian(np.linalg.norm(cap.keypoints - wanted, axis=-1)[:, 17:]) * cap.mm_per_unit
    save_calibration(args.output, off, {"detector": cap.keypoints_prim, "capture": os.path.abspath(args.input),
                                        "frames": cap.frames, "lift": args.lift, "version": __version__,
                                        "median_error_mm_before": f"{before:.3f}"})
    if not args.quiet:
        print(f"warpface: {cap.frames} frames; detected landmarks were {before:.2f} mm (median, inner 51) from the "
              f"wanted ones -> {args.output}", file=sys.stderr)
    return 0


def _cmd_info(args, argv) -> int:
    from .usd import describe_capture
    print(describe_capture(args.file))
    return 0
