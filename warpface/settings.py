"""Every tunable of warpface, in keyword-only dataclasses. Lengths are in millimetres unless a name says otherwise,
and are converted to stage units with the capture's metersPerUnit."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

__all__ = ["RBFSettings", "RefineSettings", "InsertionSettings", "TrackSettings"]

RBF_KERNELS = ("linear", "thin_plate", "cubic", "gaussian", "paper")
RBF_MODES = ("displacement", "paper")


@dataclass(frozen=True, kw_only=True)
class RBFSettings:
    """The key-point deformation D(K^0 -> K^t) of paper section 4.

    kernel:    'linear' (phi = -r, the 3-D biharmonic spline), 'thin_plate' (r^2 log r), 'cubic' (r^3),
               'gaussian' (exp(-(r/w)^2)) or 'paper' (eq. 5, exp(-r/w) / (sqrt(2 pi) w)).
    mode:      'displacement' interpolates K^t - K^0 with an affine term (points far from key points follow the
               affine motion); 'paper' interpolates absolute positions with no polynomial, as in the paper.
    affine:    include the affine term in displacement mode. Without it (and with head_motion) displacements
               decay to the rigid head motion away from key points; use a decaying kernel (gaussian) then.
    smoothing: lambda added to the kernel matrix diagonal (scipy RBFInterpolator's convention, in the kernel's
               units); 0 interpolates the key points exactly.
    width_mm:  width w of the gaussian/paper kernels; None takes ``width_factor`` times the median
               nearest-neighbour spacing of the reference key points.
    width:     'global' (one width for every centre) or 'local' (each centre ``width_factor`` times its mean
               distance to its 3 nearest key points, within 0.5-1x the global width); ignored with width_mm.
    lip_split_mm: let the lips part: distances across the mouth's slit (from the iBUG inner-lip landmarks 60-67)
               grow by up to twice this, through a fourth coordinate (warpface.lips); 0 = plain 3-D distances.
               Displacement mode only (the paper's variant has none); needs landmark ids 8, 27 and 60-67 in the
               iBUG 68-point numbering, and is off without them.
    lip_reach_mm: the split fades out over 2.5 times this above and below the slit (along the mouth it tapers
               like an elliptical opening, to 0 at the corners, where the lips join).
    landmark_smoothing: extra lambda at the landmarks only (the key points that section 5 adds keep
               ``smoothing``): the deformation approximates them instead of passing through them, so a landmark's
               noise is shared with its neighbours and the added key points. 0.1 (session 9; 0 before) lowered the
               true error on all six bench captures together with contour_width 1.75 (RESULTS.md).
    contour_width: the kernel width at the jaw-contour landmarks (iBUG ids 0-16), times the others': the jawbone
               carries the skin below and behind it (the chin's underside, the upper neck) far from any landmark.
               1.75 rather than session 7's 1.5: alone it trades public-quick's fast mouth (0.55 -> 0.59 mm, seed
               means) for public-jaw-brow's open jaw (0.81 -> 0.77); with landmark_smoothing 0.1 both gain.
    brow_width: the same at the brows (ids 17-26): their motion fades within a few centimetres up the forehead.
               Both apply in displacement mode with the gaussian or paper kernel, and only when every landmark id
               lies within 0-67 (the iBUG 68-point numbering); 1 = one width for all (RESULTS.md).
    """

    kernel: str = "gaussian"
    mode: str = "displacement"
    affine: bool = False
    smoothing: float = 0.1
    width_mm: float | None = None
    width_factor: float = 3.0
    width: str = "global"
    lip_split_mm: float = 10.0
    lip_reach_mm: float = 10.0
    landmark_smoothing: float = 0.1
    contour_width: float = 1.75
    brow_width: float = 0.67

    def __post_init__(self):
        if not (self.lip_split_mm >= 0 and self.lip_reach_mm > 0):
            raise ValueError(f"lip split must be >= 0 and its reach > 0, got {self.lip_split_mm}, {self.lip_reach_mm}")
        if self.kernel not in RBF_KERNELS:
            raise ValueError(f"rbf kernel must be one of {RBF_KERNELS}, got {self.kernel!r}")
        if self.mode not in RBF_MODES:
            raise ValueError(f"rbf mode must be one of {RBF_MODES}, got {self.mode!r}")
        if not self.smoothing >= 0:
            raise ValueError(f"rbf smoothing must be >= 0, got {self.smoothing}")
        if not self.width_factor > 0:
            raise ValueError(f"rbf width factor must be > 0, got {self.width_factor}")
        if not (self.contour_width > 0 and self.brow_width > 0):
            raise ValueError(f"contour and brow widths must be > 0, got {self.contour_width}, {self.brow_width}")
        if self.width_mm is not None and not self.width_mm > 0:
            raise ValueError(f"rbf width must be > 0 mm, got {self.width_mm}")
        if not self.landmark_smoothing >= 0:
            raise ValueError(f"landmark smoothing must be >= 0, got {self.landmark_smoothing}")
        if self.width not in ("global", "local"):
            raise ValueError(f"rbf width must be 'global' or 'local', got {self.width!r}")


@dataclass(frozen=True, kw_only=True)
class RefineSettings:
    """The GMM L2 patch registration that places each new key point in every frame (paper section 5.4).

    sigmas:      the coarse-to-fine Gaussian scale schedule, as fractions of the radius R.
    iterations:  majorise-minimise steps per scale.
    accel:       step multipliers tried at every step (1 is the plain MM step; larger ones over-relax along the
                 weakly constrained sliding directions); per patch the best is kept.
    source_cap:  reference points per patch at most (an even subsample).
    target_cap:  scan points per patch at most. Larger patches place key points better and cost time (new key
                 points on public-jaw-brow 1.92 / 1.73 / 1.66 mm off the truth with 96 / 256 / 512 source points,
                 RESULTS.md); the same on every device, so CPU and CUDA runs agree.
    min_inliers: share of source points with a scan point within 2 sigma, below which a frame's placement is
                 rejected (occlusion, holes, parted lips).
    stiffness:   mu of the prior that keeps motion the geometry does not constrain (sliding) at its initial
                 estimate; 0 is plain GMM L2 (worse on smooth skin: RESULTS.md).
    coarse:      > 0: first register a patch this many times R (same point caps, so sparser), and start the R
                 patch from where it lands; 0 = one scale, as the paper (RESULTS.md: better on the chin of an
                 opening jaw, worse where little moves).
    """

    sigmas: tuple = (0.15, 0.08, 0.04)
    iterations: int = 4
    accel: tuple = (1.0, 3.0)
    source_cap: int = 256
    target_cap: int = 1024
    min_inliers: float = 0.6
    stiffness: float = 0.05
    coarse: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "sigmas", tuple(float(x) for x in self.sigmas))
        object.__setattr__(self, "accel", tuple(float(x) for x in self.accel))
        if not self.sigmas or any(x <= 0 for x in self.sigmas):
            raise ValueError(f"gmm sigmas must be positive fractions of R, got {self.sigmas}")
        if self.iterations < 1:
            raise ValueError(f"gmm iterations must be at least 1, got {self.iterations}")
        for name in ("source_cap", "target_cap"):
            v = getattr(self, name)
            if v < 8:
                raise ValueError(f"patch points ({name}) must be at least 8, got {v}")
        if not 0 <= self.min_inliers <= 1:
            raise ValueError(f"min_inliers must be within 0..1, got {self.min_inliers}")
        if self.stiffness < 0:
            raise ValueError(f"gmm stiffness must be >= 0, got {self.stiffness}")
        if not (self.coarse == 0 or self.coarse > 1):
            raise ValueError(f"gmm coarse scale must be 0 (off) or above 1 (times R), got {self.coarse}")


@dataclass(frozen=True, kw_only=True)
class InsertionSettings:
    """Automatic key-point insertion (paper section 5). Defaults are the paper's values where it gives them.

    iterations:      maximum insertion iterations; 0 gives the landmark-only result.
    tolerance:       stop when the mean error improves by less than this fraction (paper: 1 %).
    candidates:      reference points sampled as candidates per iteration (paper: 4000).
    radius_mm:       neighbourhood radius R for candidate tests, the temporal filter and refinement patches.
    max_new:         key points added per iteration at most (paper: 40).
    selection:       'error' (paper 5.2) or 'random' (the paper's Table 2 ablation).
    temporal_filter: reject candidates whose error series correlates with their neighbours' below the mean (5.3).
    refine:          'gmm' (GMM L2 registration, 5.4) or 'nearest' (nearest scan point, an ablation).
    prune:           drop existing key points whose error exceeds that of the new ones (5.5).
    keep_landmarks:  never prune the input landmarks (the paper prunes them too; pruned landmarks stay in the
                     output with confidence 0, positioned by the deformation).
    error_metric:    'point' (paper: distance to the nearest point) or 'plane' (point-to-plane).
    gmm:             the patch registration of 5.4 (:class:`RefineSettings`).
    seed:            random seed; output is deterministic for a given seed.
    """

    iterations: int = 8
    tolerance: float = 0.01
    candidates: int = 4000
    radius_mm: float = 10.0
    max_new: int = 40
    selection: str = "error"
    temporal_filter: bool = True
    refine: str = "gmm"
    prune: bool = True
    keep_landmarks: bool = False
    error_metric: str = "point"
    gmm: RefineSettings = field(default_factory=RefineSettings)
    seed: int = 0

    def __post_init__(self):
        if self.iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {self.iterations}")
        if self.selection not in ("error", "random"):
            raise ValueError(f"selection must be 'error' or 'random', got {self.selection!r}")
        if self.refine not in ("gmm", "nearest"):
            raise ValueError(f"refine must be 'gmm' or 'nearest', got {self.refine!r}")
        if self.error_metric not in ("point", "plane"):
            raise ValueError(f"error_metric must be 'point' or 'plane', got {self.error_metric!r}")


@dataclass(frozen=True, kw_only=True)
class TrackSettings:
    """Everything ``warpface.track`` needs besides the capture.

    device:          'cpu', 'cuda', 'cuda:N' or None (CUDA when available).
    frames:          FrameSpec string ('0:40x2') selecting authored time codes, or None for all.
    reference_frame: time code whose points are tracked; None takes the first selected frame.
    heatmap_max_mm:  error mapped to the hot end of primvars:displayColor.
    keypoint_smoothing_frames: sigma (in frames) of the Gaussian-weighted low-pass over key-point trajectories;
                     0 keeps the per-frame values, as the paper does; 'auto' picks it per capture by generalised
                     cross-validation of the landmark trajectories (narrow for fast motion, wide for slow).
    keypoint_smoothing_neighbours: with 'auto', each landmark gets its own sigma, from the cross-validation
                     summed over itself and its nearest landmarks at the reference frame, this many in all (a still
                     nose bridge wide, the lips of a fast-opening mouth narrow); 0 = one sigma for every landmark.
    keypoint_filter: 'average' (a Gaussian moving average) or 'quadratic' (Gaussian-weighted local quadratic
                     fits: fast motion keeps its peaks, but the reference frame's estimate, at the end of the
                     capture, is noisier; better on 2 of 6 bench captures, worse on 4: RESULTS.md).
    added_smoothing_frames: the same for the key points added by section 5 (registered, not detected: their
                     noise depends on the scan's density); None: the landmarks' sigma (with per-landmark sigmas,
                     the nearest landmark's), and with 'auto' the larger of that and the new key points' own
                     cross-validated one.
    surface_projection: finally move each tracked point along the scan normal onto the scan's tangent plane
                     (at most 2 mm): removes the off-surface residual the key-point RBF leaves between key points.
    head_motion:     estimate each frame's rigid head motion (robust point-to-plane ICP of the whole reference
                     scan) and fit the RBFs to the expression in the head's frame (displacement mode only).
    head_motion_reach_mm: the head-motion fit weighs each sample by 1 - exp(-(d / this)^2), d its distance to
                     the nearest landmark: it describes the skin the landmarks' RBF does not reach (the scalp, the
                     neck), and their expression biases it less; 0 = equal weights. Used only with the jaw-contour
                     landmarks (at least 9 of iBUG 0-16): without them the open jaw is far from every landmark too.
    head_motion_shared: after four per-frame iterations, scale each sample's robust weight by its mean robust
                     weight over all frames: skin that moves with the expression in some frames is not the skull in
                     any (RESULTS.md "Session 8"); False = per-frame weights only (session 7).
    template_lips:   with a template: what says which lip a template vertex belongs to where the lips touch.
                     'mesh' (default): its mesh, by the nearer vermilion border along the surface (iBUG landmarks
                     49-53 and 55-59 on the template; else the normals), so the mesh does not web across the open mouth;
                     'normals': its fitted normal (the upper lip's inner surface faces down), session 5's rule,
                     which a fit that folds the lips defeats (RESULTS.md "Sessions 10-11").
    template_conform_mm: with a template (warpface.template): after the carried template's surface projection,
                     a smooth non-rigid ICP along the scan normals onto every frame's scan, using the scan points
                     within this distance of each vertex; 0 = off.
    frames_per_chunk: stream long captures: index, deform and measure this many frames at a time, so only one
                     chunk of scans sits on the device (None: every frame at once, fastest for short captures).
    """

    device: str | None = None
    frames: str | None = None
    reference_frame: float | None = None
    rbf: RBFSettings = field(default_factory=RBFSettings)
    insertion: InsertionSettings = field(default_factory=InsertionSettings)
    heatmap_max_mm: float = 2.0
    keypoint_smoothing_frames: float | str = "auto"
    keypoint_smoothing_neighbours: int = 4
    keypoint_filter: str = "average"
    added_smoothing_frames: float | None = None
    head_motion: bool = True
    head_motion_reach_mm: float = 20.0
    head_motion_shared: bool = True
    surface_projection: bool = True
    frames_per_chunk: int | None = None
    template_conform_mm: float = 4.0
    template_lips: str = "mesh"

    def __post_init__(self):
        k = self.keypoint_smoothing_frames
        if not (k == "auto" or (isinstance(k, (int, float)) and not isinstance(k, bool) and k >= 0)):
            raise ValueError(f"keypoint smoothing must be 'auto' or a number of frames >= 0, got {k!r}")
        n = self.keypoint_smoothing_neighbours
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"keypoint smoothing neighbours must be an integer >= 0, got {n!r}")
        if self.added_smoothing_frames is not None and not self.added_smoothing_frames >= 0:
            raise ValueError(f"added smoothing must be >= 0 frames, got {self.added_smoothing_frames}")
        if self.keypoint_filter not in ("quadratic", "average"):
            raise ValueError(f"keypoint filter must be 'quadratic' or 'average', got {self.keypoint_filter!r}")
        if not self.head_motion_reach_mm >= 0:
            raise ValueError(f"head-motion reach must be >= 0 mm, got {self.head_motion_reach_mm}")
        if self.template_lips not in ("mesh", "normals"):
            raise ValueError(f"template lips must be 'mesh' or 'normals', got {self.template_lips!r}")
        if not self.template_conform_mm >= 0:
            raise ValueError(f"template conform distance must be >= 0 mm, got {self.template_conform_mm}")
        if self.frames_per_chunk is not None and self.frames_per_chunk < 1:
            raise ValueError(f"frames_per_chunk must be at least 1, got {self.frames_per_chunk}")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)
