"""Every option of warpface, in frozen keyword-only dataclasses: the one place that states defaults, choices and
limits, and validates them. The command line is generated from these fields (:mod:`warpface.cli`), so the two
cannot drift.

Lengths are in millimetres unless a name says otherwise; they are converted to stage units with the capture's
metersPerUnit where they are used.

Each field's metadata holds its help text and, where it has one, its command-line flag (``flag``), metavar,
choices (one registry tuple per option list, below), bounds (``ge``, ``gt``, ``le``) and parser (``parse``, for
values that are not a plain number or string). A field with ``cli=False`` is for the Python API only.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

__all__ = ["CaptureSettings", "HeadMotionSettings", "TemporalSettings", "RBFSettings", "InsertionSettings",
           "RegistrationSettings", "ColourFlowSettings", "TrackSettings", "LiftSettings", "LandmarkSettings", "TemplateSettings",
           "OutputSettings", "PipelineSettings", "TransferSettings", "ScannerSettings", "settings_json"]

# the option registries: every choice list, once
RBF_KERNELS = ("linear", "thin_plate", "cubic", "gaussian", "paper")
RBF_MODES = ("displacement", "paper")
RBF_WIDTHS = ("global", "local")
LOWPASS_FILTERS = ("average", "quadratic")
HEAD_ESTIMATES = ("auto", "scan", "landmarks")
RBF_SELECTIONS = ("auto", "fixed")
SELECTIONS = ("error", "random")
REFINERS = ("gmm", "nearest")
SLIDINGS = ("auto", "full", "normal")
ERROR_METRICS = ("point", "plane")
PROJECTION_PLANES = ("fitted", "nearest")
LIFT_COMBINE = ("triangulate", "mean", "best")
CHIN_CHOICES = ("auto", "on", "off")
TEMPLATE_LIPS = ("mesh", "normals")
TEMPLATE_FITS = ("wrap", "track", "landmarks")
LAYOUTS = ("single", "per-frame-prims", "clips")
TRANSFER_METHODS = ("displacement", "paper")
CORRESPONDENCES = ("surface", "tracked", "landmarks")
COLOUR_SOURCES = ("scan", "images", "off")


def opt(default, help: str, **meta):
    """A settings field with its help text and command-line metadata (see the module docstring)."""
    return field(default=default, metadata={"help": help, **meta})


def group(cls, title: str, **meta):
    """A nested settings field: ``cls()`` by default, one argument group titled ``title`` on the command line."""
    return field(default_factory=cls, metadata={"group": title, **meta})


# parsers of the values that are not plain numbers or strings (command line and API alike)
def parse_floats(text) -> tuple:
    """'a,b,c' (or a sequence) -> a tuple of floats."""
    if isinstance(text, str):
        try:
            return tuple(float(x) for x in text.split(","))
        except ValueError:
            raise ValueError(f"expected comma-separated numbers, got {text!r}") from None
    return tuple(float(x) for x in text)


def parse_xyz(text) -> tuple:
    """'X,Y,Z' (or a 3-sequence) -> a 3-tuple of floats."""
    v = parse_floats(text)
    if len(v) != 3:
        raise ValueError(f"expected X,Y,Z, got {text!r}")
    return v


def parse_sigma(text):
    """'auto' or a number of frames >= 0."""
    if text == "auto":
        return text
    if isinstance(text, bool):
        raise ValueError(f"expected 'auto' or a number of frames, got {text!r}")
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"expected 'auto' or a number of frames, got {text!r}") from None
    if not v >= 0:
        raise ValueError(f"expected 'auto' or a number of frames >= 0, got {text!r}")
    return v if isinstance(text, str) else text


def parse_weight(text):
    """'auto', 'off' (0) or a weight in [0, 1]."""
    if text == "auto":
        return text
    if text == "off":
        return 0.0
    try:
        v = float(text) if not isinstance(text, bool) else None
    except (TypeError, ValueError):
        v = None
    if v is None or not 0.0 <= v <= 1.0:
        raise ValueError(f"expected 'auto', 'off' or a weight from 0 to 1, got {text!r}")
    return v if isinstance(text, str) else text


def parse_patch_points(text) -> tuple:
    """'SRC[,TGT]' (TGT defaults to 4 x SRC) or a pair -> (source points, target points)."""
    try:
        if isinstance(text, str):
            parts = [int(x) for x in text.split(",")]
        else:
            parts = [int(x) for x in text]
        if not 1 <= len(parts) <= 2:
            raise ValueError
    except (TypeError, ValueError):
        raise ValueError(f"expected SRC or SRC,TGT (whole numbers), got {text!r}") from None
    return (parts[0], parts[1] if len(parts) == 2 else 4 * parts[0])


class _Validated:
    """The one validator: choices and bounds from each field's metadata, then the class's own cross-field rules."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v, m = getattr(self, f.name), f.metadata
            if "parse" in m and v is not None:
                v = m["parse"](v)
                object.__setattr__(self, f.name, v)
            label = f"{type(self).__name__}.{f.name}"
            if "choices" in m and v not in m["choices"]:
                raise ValueError(f"{label} must be one of {m['choices']}, got {v!r}")
            if v is None or isinstance(v, (str, tuple)) or dataclasses.is_dataclass(v):
                continue
            if isinstance(v, bool) and ("ge" in m or "gt" in m):
                raise ValueError(f"{label} must be a number, got {v!r}")
            if "ge" in m and not v >= m["ge"]:
                raise ValueError(f"{label} must be >= {m['ge']}, got {v!r}")
            if "gt" in m and not v > m["gt"]:
                raise ValueError(f"{label} must be > {m['gt']}, got {v!r}")
            if "le" in m and not v <= m["le"]:
                raise ValueError(f"{label} must be <= {m['le']}, got {v!r}")
        self._check()

    def _check(self):
        """Rules that involve more than one field (none by default)."""


@dataclass(frozen=True, kw_only=True)
class CaptureSettings(_Validated):
    """What to read from a capture (warpface.read_capture): prims and frames."""

    frames: str | None = opt(None, "time codes to track, e.g. 0:40x2 or 1,5,10:20 (default: all)",
                             metavar="FRAMESPEC")
    reference_frame: float | None = opt(None, "time code whose points are tracked (default: the first selected)",
                                        metavar="T")
    scan_prim: str | None = opt(None, "scan prim (default /Capture/scan, else the only animated PointBased prim)",
                                metavar="PATH")
    keypoints_prim: str | None = opt(None, "key-points prim (default /Capture/landmarks)", metavar="PATH")
    colours: str = opt("scan", "each scan point's colour, which holds the key points' registration where the skin's "
                       "pattern matches: scan (the scan's primvars:displayColor, or a mesh scan's texture, where it "
                       "has them), images (the point's colour in the capture's camera images, for point clouds that "
                       "carry none), off", choices=COLOUR_SOURCES)

    def _check(self):
        if self.frames is not None:
            from .frames import parse_frame_spec
            parse_frame_spec(self.frames)


@dataclass(frozen=True, kw_only=True)
class HeadMotionSettings(_Validated):
    """The per-frame rigid head motion (warpface.rigid): robust point-to-plane ICP of the whole reference scan onto
    every frame; the RBFs then model the expression in the head's frame (displacement mode only).
    """

    enabled: bool = opt(True, "skip the per-frame rigid head-motion estimate", flag="--no-head-motion")
    estimate: str = opt("scan", "scan: robust ICP of the whole reference scan onto every frame; landmarks: a robust "
                        "rigid fit of the landmarks alone; auto: the scan's, the landmarks' or none, whichever leaves "
                        "the deformed reference scan nearest every frame's scan (a face mask with little rigid skin "
                        "can make the scan's fit follow the expression)", flag="--head-motion",
                        choices=HEAD_ESTIMATES)
    reach_mm: float = opt(20.0, "the fit weighs each sample by 1 - exp(-(d/MM)^2), d its distance to the nearest "
                          "landmark: the skin beyond the landmarks is what follows the skull, and a raised brow or an "
                          "open jaw biases it less; 0 = equal weights. Needs the jaw-contour landmarks (iBUG 0-16), "
                          "or see --head-motion-jaw-fade-mm",
                          flag="--head-motion-reach-mm", metavar="MM", ge=0.0)
    jaw_fade_mm: float = opt(0.0, "without the jaw-contour landmarks (detected landmarks leave them out; an "
                             "inner-51 scheme has none), weigh the samples by their distance to the landmarks all "
                             "the same, leaving out the skin below the lower lip (iBUG 55-59), which rides on the "
                             "jaw, and fading it in over MM above it, along the mouth-to-brows direction; 0 = equal "
                             "weights for such landmarks. 15 helps a capture whose jaw opens wide and hurts others "
                             "(benchmarks/RESULTS.md)", flag="--head-motion-jaw-fade-mm", metavar="MM", ge=0.0)
    shared: bool = opt(True, "weigh the fit's samples frame by frame only (default: after four per-frame "
                       "iterations each sample's robust weight is scaled by its mean over all frames, so skin that "
                       "moves with the expression in any frame counts less in every frame)",
                       flag="--head-motion-per-frame")


@dataclass(frozen=True, kw_only=True)
class TemporalSettings(_Validated):
    """The low-pass over key-point trajectories (warpface.temporal), in the head's frame."""

    sigma_frames: float | str = opt("auto", "Gaussian sigma over key-point trajectories, in frames; 0 = off (the "
                                    "paper); auto = chosen per landmark by generalised cross-validation of the "
                                    "landmark tracks", flag="--keypoint-smoothing", metavar="FRAMES|auto",
                                    parse=parse_sigma)
    neighbours: int = opt(4, "with auto: each landmark's sigma minimises the cross-validation score summed over "
                          "it and its nearest landmarks, N in all; 0 = one sigma for every landmark",
                          flag="--keypoint-smoothing-neighbours", metavar="N", ge=0)
    filter: str = opt("average", "a Gaussian moving average, or Gaussian-weighted local quadratic fits, which keep "
                      "fast motion's peaks but estimate the reference frame less well", flag="--keypoint-filter",
                      choices=LOWPASS_FILTERS)
    added_sigma_frames: float | None = opt(None, "sigma for the key points added by section 5 (default: the "
                                           "nearest landmark's, or with auto their own cross-validated one where "
                                           "that is larger, as on sparse scans)", flag="--added-smoothing",
                                           metavar="FRAMES", ge=0.0)

    def _check(self):
        if isinstance(self.neighbours, bool) or not isinstance(self.neighbours, int):
            raise ValueError(f"TemporalSettings.neighbours must be an integer >= 0, got {self.neighbours!r}")


@dataclass(frozen=True, kw_only=True)
class RBFSettings(_Validated):
    """The key-point deformation D(K^0 -> K^t) of paper section 4 (warpface.rbf)."""

    kernel: str = opt("gaussian", "RBF kernel: linear (-r, the 3-D biharmonic spline), thin_plate, cubic, gaussian "
                      "(exp(-(r/w)^2)) or paper (eq. 5)", choices=RBF_KERNELS)
    mode: str = opt("displacement", "displacement: interpolate K^t - K^0; paper: absolute positions, no polynomial",
                    choices=RBF_MODES)
    affine: bool = opt(False, "add an affine term to displacement mode (without it, displacements decay to the "
                       "rigid head motion away from the key points)")
    smoothing: float = opt(0.1, "RBF smoothing lambda, added to the kernel matrix diagonal (scipy's convention); "
                           "0 interpolates the key points exactly", ge=0.0)
    width_mm: float | None = opt(None, "gaussian/paper kernel width (default: --width-factor x the median "
                                 "key-point spacing)", gt=0.0)
    width_factor: float = opt(3.0, "that width as a multiple of the median nearest-neighbour spacing of the key "
                              "points at the reference frame", metavar="F", gt=0.0)
    width: str = opt("global", "one kernel width for every key point, or each its own from its local spacing "
                     "(3 x its mean distance to its 3 nearest, within 0.5-1 x the global one)", choices=RBF_WIDTHS)
    lip_split_mm: float = opt(10.0, "let touching lips part: RBF distances across the mouth's slit (iBUG inner-lip "
                              "landmarks 60-67) grow by up to 2 x MM through a fourth coordinate; 0 = off; "
                              "displacement mode only, needs ids 8, 27, 60-67", metavar="MM", ge=0.0)
    lip_reach_mm: float = opt(10.0, "the lip split fades out over 2.5 x MM above and below the slit; along it, it "
                              "tapers to 0 at the mouth corners", metavar="MM", gt=0.0)
    landmark_smoothing: float = opt(0.1, "extra smoothing lambda at the landmarks only: the deformation "
                                    "approximates them, and the key points section 5 adds carry the detail",
                                    metavar="LAMBDA", ge=0.0)
    contour_width: float = opt(1.75, "kernel width at the jaw-contour landmarks (iBUG 0-16) as a multiple of the "
                               "others': the jawbone carries the chin's underside and the neck; 1 = one width",
                               metavar="F", gt=0.0)
    brow_width: float = opt(0.67, "the same at the brows (iBUG 17-26), whose motion fades up the forehead",
                            metavar="F", gt=0.0)
    select: str = opt("fixed", "auto: these settings compete with a thin-plate "
                      "spline with an affine term, and the one whose leave-one-out error over the landmarks' motion "
                      "is lowest deforms the capture (the landmarks say which generalises); fixed: these settings "
                      "as given", flag="--rbf-select", choices=RBF_SELECTIONS)


@dataclass(frozen=True, kw_only=True)
class InsertionSettings(_Validated):
    """Automatic key-point insertion (paper section 5, warpface.insertion); the paper's values where it gives
    them.
    """

    iterations: int = opt(8, "key-point insertion iterations at most; 0 = landmarks only", ge=0)
    tolerance: float = opt(0.01, "stop when the mean error improves by less than this fraction (paper: 1 %)")
    candidates: int = opt(4000, "reference points sampled as candidates per iteration (paper)", ge=1)
    radius_mm: float = opt(10.0, "neighbourhood radius R of the candidate tests, the temporal filter and the "
                           "registered patches", gt=0.0)
    max_new: int = opt(40, "key points added per iteration at most (paper)", ge=1)
    selection: str = opt("error", "candidate selection: error (5.2) or random (the paper's Table 2 ablation)",
                         choices=SELECTIONS)
    temporal_filter: bool = opt(True, "skip the temporal-consistency filter (5.3)", flag="--no-temporal-filter")
    refine: str = opt("gmm", "placement of new key points: gmm (GMM L2 registration, 5.4) or nearest (the "
                      "ablation)", choices=REFINERS)
    sliding: str = opt("auto", "what a new key point takes of its registration's shift: full (the paper), normal (only "
                       "the part along the scan's normal), auto = full, unless the registrations slide along the "
                       "skin no more than they do onto the reference scan itself (its two halves, a surface that "
                       "did not move): then what they slid is their noise, and only the normal part is kept",
                       choices=SLIDINGS)
    prune: bool = opt(True, "never drop existing key points (5.5 drops those whose error exceeds the new ones')",
                      flag="--no-prune")
    keep_landmarks: bool = opt(False, "never prune the input landmarks (the paper prunes them too; pruned ones stay "
                               "in the output with confidence 0)")
    error_metric: str = opt("point", "error field: point (distance to the nearest scan point, the paper) or plane "
                            "(point-to-plane)", choices=ERROR_METRICS)
    landmark_registration: float | str = opt(
        "auto", "before the insertion, blend each landmark's position in every frame with the registration of its "
        "reference patch into that frame (the GMM of 5.4): auto = per landmark, weighted by the two tracks' "
        "frame-to-frame jitter (a noisy detector leans on the scan, exact landmarks stay), and kept only where the "
        "landmarks left out of the deformation say it helps (on large expressions a rigid patch slides); a number = "
        "the registration's weight from 0 to 1, kept where it lowers the scan error; off (0) = the given positions "
        "(the paper)", metavar="auto|off|W", parse=parse_weight)
    holdout: float = opt(0.0, "share of the landmarks held back to judge each iteration: one is undone when the "
                         "deformation fitted without them misses them by more than before (key points that slid, "
                         "which the nearest-point error cannot see); 0 = off. Off by default: noisy landmarks also "
                         "stop iterations that help", metavar="F", ge=0.0, le=0.5)


@dataclass(frozen=True, kw_only=True)
class RegistrationSettings(_Validated):
    """The GMM L2 patch registration that places each new key point in every frame (paper section 5.4,
    warpface.registration).
    """

    sigmas: tuple = opt((0.15, 0.08, 0.04), "coarse-to-fine Gaussian scales, as fractions of R",
                        flag="--gmm-sigmas", metavar="S,S,...", parse=parse_floats)
    iterations: int = opt(4, "majorise-minimise steps per scale", flag="--gmm-iterations", metavar="N", ge=1)
    accel: tuple = opt((1.0, 3.0), "step multipliers tried at every step (1 is the plain MM step; larger ones "
                       "over-relax along weakly constrained sliding directions); per patch the best is kept",
                       parse=parse_floats, cli=False)
    patch_points: tuple = opt((256, 1024), "points per registered patch at most: reference patch SRC, scan patch "
                              "TGT (default TGT: 4 x SRC), the same on every device; more place key points better "
                              "and cost time", metavar="SRC[,TGT]", parse=parse_patch_points)
    reach: float = opt(2.5, "Gauss transforms sum only the pairs within REACH x 2 sigma, whose weights are above "
                       "exp(-REACH^2) (0.2 % at 2.5): the rest change the moments by less than the scan's noise",
                       metavar="REACH", gt=0.0, cli=False)
    min_inliers: float = opt(0.6, "reject a frame's placement when less of the patch than this finds the scan "
                             "(occlusion, holes, parted lips)", metavar="F", ge=0.0, le=1.0)
    stiffness: float = opt(0.05, "prior that keeps sliding the geometry cannot see at the current estimate; 0 = "
                           "plain GMM L2", flag="--gmm-stiffness", metavar="MU", ge=0.0)
    colour: float = opt(3.0, "where the scans carry colours (primvars:displayColor), register each patch in position "
                        "and colour: a luminance difference as large as the patch's mean counts as LAMBDA x R of "
                        "distance, so the skin's texture holds a patch that the smooth geometry lets slide; 0 = "
                        "position only", flag="--colour-weight", metavar="LAMBDA", ge=0.0)
    coarse: float = opt(0.0, "first register a patch F x R (same point caps, so sparser) and start the R patch "
                        "where it lands: it sees the shape under skin that slides, but bends less; 0 = one scale",
                        flag="--gmm-coarse", metavar="F", ge=0.0)

    def _check(self):
        if not self.sigmas or any(x <= 0 for x in self.sigmas):
            raise ValueError(f"RegistrationSettings.sigmas must be positive fractions of R, got {self.sigmas}")
        if min(self.patch_points) < 8:
            raise ValueError(f"RegistrationSettings.patch_points must be at least 8 each, got {self.patch_points}")
        if not (self.coarse == 0 or self.coarse > 1):
            raise ValueError(f"RegistrationSettings.coarse must be 0 (off) or above 1 (times R), got {self.coarse}")


@dataclass(frozen=True, kw_only=True)
class ColourFlowSettings(_Validated):
    """The colour flow (warpface.surface_flow): where the scans carry colours, the last stage slides each tracked
    point along the scan's surface until the skin's pattern around it matches its reference frame's (a
    Lucas-Kanade flow on the surface), which moves the skin between the key points that the geometry lets slide.
    """

    iterations: int = opt(4, "Gauss-Newton steps of the colour flow; 0 = off (only scans with colours flow)",
                          flag="--colour-flow", metavar="N", ge=0)
    blur_mm: float = opt(1.3, "the scale of the colour read at a point: a Gaussian of MM over the scan's points, "
                         "and at least 0.75 of their spacing, so that every frame's sampling reads about the same "
                         "colour",
                         flag="--colour-flow-blur-mm", metavar="MM", gt=0.0)
    window_mm: float = opt(6.5, "each point's step is fitted to the pattern of its reference neighbours within MM "
                           "(a Gaussian of that width, at most 64 of them; at least 5 blur widths): wide enough to see "
                           "the pattern, small enough to bend with the skin", flag="--colour-flow-window-mm", metavar="MM", gt=0.0)
    prior_mm: float = opt(0.35, "how far along the skin the key points' placement is trusted: a point moves farther "
                          "only where the pattern around it says so clearly (each colour read is weighed by its own "
                          "noise, and a gradient by its signal-to-noise ratio, so plain skin stays put)",
                          flag="--colour-flow-prior-mm", metavar="MM", gt=0.0)
    step_mm: float = opt(0.2, "the largest move a step makes, so that a step never jumps past a feature of the "
                         "pattern", flag="--colour-flow-step-mm", metavar="MM", gt=0.0)

    def _check(self):
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int):
            raise ValueError(f"ColourFlowSettings.iterations must be an integer >= 0, got {self.iterations!r}")


@dataclass(frozen=True, kw_only=True)
class TrackSettings(_Validated):
    """Everything :func:`warpface.track` needs besides the capture."""

    device: str | None = opt(None, "cpu, cuda or cuda:N (default: cuda when available)")
    seed: int = opt(0, "random seed: the output is deterministic for a given seed")
    head_motion: HeadMotionSettings = group(HeadMotionSettings, "rigid head motion")
    temporal: TemporalSettings = group(TemporalSettings, "key-point low-pass over time")
    rbf: RBFSettings = group(RBFSettings, "RBF deformation (paper section 4)")
    insertion: InsertionSettings = group(InsertionSettings, "key-point insertion (paper section 5)")
    registration: RegistrationSettings = group(RegistrationSettings,
                                               "GMM L2 placement of new key points (paper section 5.4)")
    colour_flow: ColourFlowSettings = group(ColourFlowSettings, "colour flow along the skin (scans with colours)")
    surface_projection: bool = opt(True, "skip the final snap of tracked points onto the scan's tangent planes "
                                   "(at most 5 mm)", flag="--no-surface-projection")
    projection_plane: str = opt("fitted", "the plane the final snap puts a tracked point on: fitted (the plane of "
                                "its nearest scan point's neighbours within 2.5 point spacings, which averages out "
                                "the scanner's noise) or nearest (that scan point's own tangent plane)",
                                choices=PROJECTION_PLANES)
    frames_per_chunk: int | None = opt(None, "stream long captures: index, deform and measure N frames at a time, "
                                       "so only one chunk of scans is on the device (same result)", metavar="N",
                                       ge=1)

    def to_json(self) -> str:
        """The settings as sorted JSON (provenance)."""
        return settings_json(self)


@dataclass(frozen=True, kw_only=True)
class LiftSettings(_Validated):
    """How image landmarks become 3-D key points on a frame's scan (warpface.lift)."""

    radius_px: float = opt(2.0, "image footprint of a ray: scan points projecting within it lie on the ray",
                           gt=0.0, cli=False)
    search_px: float = opt(24.0, "how far to look for the surface when nothing lies on the ray; beyond it the "
                           "landmark is missing", cli=False)
    tolerance_mm: float = opt(4.0, "depth band behind the nearest point that still counts as the front surface",
                              cli=False)
    edge_px: float = opt(8.0, "a surface more than jump_mm in front of the ray's hit within edge_px of the landmark "
                         "means the ray slipped past an edge; the landmark goes on that edge", cli=False)
    jump_mm: float = opt(10.0, "see edge_px", cli=False)
    combine: str = opt("triangulate", "how views combine: triangulate the rays (then back onto the scan), the mean "
                       "of the per-view surface points, or the best view", flag="--lift", choices=LIFT_COMBINE)
    max_disagreement_mm: float = opt(5.0, "views whose ray passes further than this from the combined point are "
                                     "dropped", cli=False)
    min_confidence: float = opt(0.2, "per-view confidence below which a view is not used", cli=False)

    def _check(self):
        if self.search_px < self.radius_px:
            raise ValueError("LiftSettings needs radius_px <= search_px")


@dataclass(frozen=True, kw_only=True)
class LandmarkSettings(_Validated):
    """Key points detected in a capture's images (warpface.detection), or in renders of its scan."""

    backend: str | None = opt(None, "detect the key points in the images even when a key-points prim exists: "
                              "dlib, mediapipe, opencv-lbf:PATH, or several joined by + (dlib+mediapipe: each "
                              "landmark their mean) (default when needed: the first installed)",
                              flag="--landmarks", metavar="BACKEND")
    optical_flow: bool = opt(False, "refine the 2-D landmarks between frames with Lucas-Kanade flow (each detection "
                             "blended with where the flow carries the last frame's; off by default: dlib's median "
                             "over face boxes is steadier, and tracking is as good or better without it)",
                             flag="--flow")
    flow_weight: float = opt(1.0, "with --flow, the weight of the flow-carried position against the new detection "
                             "(0 = detection only)", ge=0.0, cli=False)
    flow_max_error_px: float = opt(1.0, "forward-backward flow error above which the flow is not trusted",
                                   gt=0.0, cli=False)
    despike_mm: float = opt(5.0, "a lifted landmark further than this from what its trajectory predicts is a "
                            "spike (a ray that found the wrong surface) and missing there; 0 = off", ge=0.0,
                            cli=False)
    contour: bool = opt(False, "also use the 17 jaw-contour landmarks (silhouette points that slide over the "
                        "skin; left out by default, but see --chin)")
    chin: str = opt("auto", "the contour's five chin landmarks (iBUG 6-10), which follow an opening jaw: auto uses "
                    "them where the landmark-only deformation with them leaves the reference scan clearly nearer "
                    "every frame's scan (a wide-open jaw), on always, off never", choices=CHIN_CHOICES)
    inner_lip: bool = opt(False, "also use the 8 inner-lip landmarks (iBUG 60-67: the edge of the mouth's "
                          "opening, which slides over the lips as the jaw opens; left out by default)")
    calibration: str | None = opt(None, "per-landmark offsets from `warpface calibrate`, mapping the detector's "
                                  "landmark definitions onto your template's", flag="--landmark-calibration",
                                  metavar="FILE.json")
    scan_views: int = opt(0, "no images and no key points? detect the landmarks in N renders of the scan "
                          "itself, in its colours where it has them, else grey (an arc of cameras in front of the "
                          "face; see --face-forward)", metavar="N", ge=0)
    face_forward: tuple = opt((0.0, 0.0, 1.0), "the direction the face looks, for --scan-views", metavar="X,Y,Z",
                              parse=parse_xyz)
    lift: LiftSettings = group(LiftSettings, "")


@dataclass(frozen=True, kw_only=True)
class TemplateSettings(_Validated):
    """An artist's template mesh tracked instead of the scan points (warpface.template)."""

    path: str | None = opt(None, "track this mesh instead of the scan points: its default prim holds 'face' (a "
                           "Mesh, with UVs if you like) and 'landmarks' (Points whose ids match the capture's key "
                           "points); it is fitted to the reference frame first", flag="--template",
                           metavar="HEAD.usd")
    fit: str = opt("wrap", "how the template is placed on the reference frame: wrap, an optimal-step non-rigid ICP "
                   "(each vertex keeps a locally affine map, relaxed from stiff to soft, with the landmarks as "
                   "constraints), so vertices land on their anatomical counterparts; track, the tracker's own fit "
                   "(landmark RBF, key-point insertion, snap to the scan), which keeps contact but lets vertices slide; "
                   "landmarks, a thin-plate map through the landmarks alone, for a scan too noisy or too incomplete "
                   "to steer the fit (each then closes its gap to the scan along the normals)",
                   flag="--template-fit", choices=TEMPLATE_FITS)
    coverage: float = opt(0.0, "with --template-fit wrap: how hard the scan that no template vertex covers pulls "
                          "the nearest one, per unit of skin against the template's own matches (100 places the "
                          "template closer on most faces, but the lips web more often in the tracked frames: "
                          "benchmarks/RESULTS.md), so the wrap takes the face's proportions from the scan too, at "
                          "the jaw's sides and under the chin; 0 = off, the template's matches alone. The template's "
                          "open border and its two rings are never pulled, so a scan that reaches past the template "
                          "does not stretch it", flag="--template-coverage", metavar="WEIGHT", ge=0.0)
    conform_mm: float = opt(4.0, "after carrying it, close the template's gap to each frame's scan along the scan "
                            "normals, from scan points within MM of a vertex, smoothed over the mesh; 0 = off",
                            flag="--template-conform-mm", metavar="MM", ge=0.0)
    lips: str = opt("mesh", "which lip a vertex goes with where the lips touch: mesh, the nearer lip along the "
                    "template's surface (needs its iBUG landmarks 49-53 and 55-59), so the mesh does not web "
                    "across the open mouth; normals, its fitted normal", flag="--template-lips",
                    choices=TEMPLATE_LIPS)


@dataclass(frozen=True, kw_only=True)
class OutputSettings(_Validated):
    """What `warpface usd` writes besides the point cache's contents (warpface.usd.write_tracked)."""

    layout: str = opt("single", "single: one animated prim; per-frame-prims: a static prim per frame with "
                      "animated visibility (Maya's native importer); clips: per-frame layers in OUT_clips/ stitched "
                      "with value clips (long captures)", choices=LAYOUTS)
    include_scan: bool = opt(False, "reference the input scan under /Tracked/scan, to overlay it in a DCC")
    heatmap_max_mm: float = opt(2.0, "error at the red end of displayColor", gt=0.0)
    report: str | None = opt(None, "write the run summary and per-iteration table as JSON", metavar="FILE.json")
    plot: str | None = opt(None, "draw the convergence curve (needs matplotlib: pip install 'warpface[plot]')",
                           metavar="FILE.png")


@dataclass(frozen=True, kw_only=True)
class PipelineSettings(_Validated):
    """A whole `warpface usd` run (:func:`warpface.track_file`): read, detect, track, place a template, write."""

    capture: CaptureSettings = group(CaptureSettings, "frames and prims")
    landmarks: LandmarkSettings = group(LandmarkSettings,
                                        "key points from images (when the capture has cameras instead of landmarks)")
    track: TrackSettings = group(TrackSettings, "tracking")
    template: TemplateSettings = group(TemplateSettings, "template mesh")
    output: OutputSettings = group(OutputSettings, "output")


@dataclass(frozen=True, kw_only=True)
class TransferSettings(_Validated):
    """Motion transfer onto another face (paper section 6, warpface.transfer)."""

    method: str = opt("displacement", "displacement (dense correspondence, copied displacements) or paper "
                      "(section 6 as written)", choices=TRANSFER_METHODS)
    alpha: float = opt(1.0, "strength of the transferred motion (paper eq. 8)")
    head_motion: bool = opt(False, "separate the source's rigid head motion and apply it to the target",
                            also=("remove_head_motion",))
    remove_head_motion: bool = opt(False, "take displacements in the source head's frame (the tracker's "
                                   "/Tracked/head, else a trimmed Kabsch fit of the tracked points)", cli=False)
    keypoints: int = opt(500, "target key points sampled by the paper method", ge=1, cli=False)
    scale: bool = opt(False, "carry displacements through the local Jacobian of the landmark map (the faces' "
                      "proportions); expression displacements of ICT identities do not scale with face size",
                      cli=False)
    correspondence: str = opt("surface", "how target points find their source points: surface (landmark "
                              "thin-plate map, then the nearest source point facing the same way, refined by "
                              "smooth non-rigid ICP), tracked (the source face tracked onto the target) or "
                              "landmarks (the map and the plain nearest point)", choices=CORRESPONDENCES)
    refine: int = opt(16, "ICP rounds of the surface correspondence", ge=0, cli=False)
    refine_points: int = opt(1500, "target points that steer each ICP round (drawn afresh every round)", ge=1,
                             cli=False)
    refine_reverse: int = opt(1500, "source points that steer it the other way (0: one-way)", ge=0, cli=False)
    refine_smoothing: float = opt(2.0, "the steering points' smoothing in the last round (unit-free, at a face "
                                  "scale of about 38 across)", ge=0.0, cli=False)
    refine_anneal: float = opt(2.0, "the smoothing is this many times larger each round before (stiff to soft)",
                               ge=1.0, cli=False)
    facing_cos: float = opt(0.5, "least cosine between a target point's mapped normal and its match's, from a "
                            "mesh source (keeps a lip from matching the facing lip)", ge=-1.0, le=1.0, cli=False)
    facing_cos_points: float = opt(0.2, "the same from a point-cloud source: where the lids curl into the eyes, "
                                   "one face's normal can turn 60 degrees or more from the other's at the same "
                                   "skin, and the two sides of a lip or lid still face apart", ge=-1.0, le=1.0,
                                   cli=False)
    displacement_smoothing: int = opt(1, "from a point-cloud source onto a mesh target: umbrella passes over the "
                                      "target's edges, each moving a copied displacement halfway to its "
                                      "neighbours' mean (0: none)", ge=0)
    seed: int = opt(0, "seed of the ICP's steering points", cli=False)
    device: str | None = opt(None, "cpu, cuda or cuda:N (default: cuda when available)")


def parse_size(text) -> tuple:
    """'WxH' (or a pair) -> (W, H) pixels, each at least 16."""
    try:
        w, h = (int(v) for v in (text.lower().split("x") if isinstance(text, str) else text))
    except (TypeError, ValueError):
        raise ValueError(f"expected WxH pixels, got {text!r}") from None
    if w < 16 or h < 16:
        raise ValueError(f"expected at least 16x16 pixels, got {text!r}")
    return (w, h)


@dataclass(frozen=True, kw_only=True)
class ScannerSettings(_Validated):
    """The virtual multi-view rig of `warpface synth` (warpface.synth)."""

    cameras: int = opt(3, "cameras on an arc in front of the face", ge=1)
    spread_deg: float = opt(35.0, "yaw of the outer cameras")
    distance_mm: float = opt(600.0, "camera distance from the face centre", gt=0.0)
    image_size: tuple = opt((512, 512), "image size in pixels", metavar="WxH", parse=parse_size)
    points: int = opt(100_000, "scan points per frame (the union of all views, subsampled)", ge=1)
    noise_mm: float = opt(0.1, "depth noise sigma along each ray", ge=0.0)
    outliers: float = opt(0.002, "fraction of stray points in the face's box", ge=0.0, le=1.0)
    forward: tuple = opt((0.0, 0.0, 1.0), "the direction the face looks, in stage axes", metavar="X,Y,Z",
                         parse=parse_xyz)
    up: tuple = opt((0.0, 1.0, 0.0), "the face's up direction, in stage axes", metavar="X,Y,Z", parse=parse_xyz,
                    cli=False)
    seed: int = opt(0, "seed of the noise, the outliers and the subsampling")


def settings_json(settings) -> str:
    """Any settings object as sorted JSON (provenance)."""
    return json.dumps(dataclasses.asdict(settings), sort_keys=True)
