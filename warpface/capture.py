"""The in-memory capture, independent of USD."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import ibug
from .errors import WarpfaceError
from .geometry import Topology

__all__ = ["Capture"]


@dataclass
class Capture:
    """A time-sampled face capture.

    times:      (T,) float64 authored time codes, ascending.
    scans:      T arrays (n_t, 3) float32, stage units; the point count may differ per frame.
    keypoints:  (T, K, 3) float32; NaN where a key point is missing in a frame. None until detected when the
                capture has cameras with images instead of a key-points prim (warpface.detect_keypoints returns a copy
                with them).
    keypoint_ids: (K,) int64 (their order when the file authors none: keypoint_ids_authored False).
    keypoint_names: K strings or None. keypoint_confidence: (T, K) float32 or None.
    views:      the cameras with images (warpface.cameras.View), or an empty list.
    reference:  index into ``times`` of the frame whose points are tracked.
    topology:   the reference frame's mesh topology, or None for a point cloud.
    skipped_times: (S,) time codes of frames the capture has but cannot be tracked (an empty scan), and
    skipped_keypoints (S, K, 3) their key points (NaN where missing) or None: the output still gets a sample there
    (warpface.gaps).
    colours:    T arrays (n_t,) float32, each scan point's luminance (the scan's ``primvars:displayColor``, one
    per point), or None: a textured capture's skin pattern, which holds the key-point placement where the geometry
    is smooth (warpface.registration).
    optional_keypoints: (O,) int64 key-point ids the tracker uses only where the scans say they help, or None
    (detected chin landmarks with --chin auto: Tracker.landmark_candidates).
    """

    path: str
    scan_prim: str
    keypoints_prim: str
    times: np.ndarray
    scans: list
    keypoints: np.ndarray | None
    keypoint_ids: np.ndarray | None
    keypoint_names: list | None = None
    keypoint_confidence: np.ndarray | None = None
    views: list = field(default_factory=list)
    topology: Topology | None = None
    reference: int = 0
    meters_per_unit: float = 0.01
    up_axis: str = "Y"
    time_codes_per_second: float = 24.0
    frames_per_second: float = 24.0
    warnings: list = field(default_factory=list)
    keypoint_ids_authored: bool = True
    skipped_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    skipped_keypoints: np.ndarray | None = None
    colours: list | None = None
    optional_keypoints: np.ndarray | None = None

    @property
    def mm_per_unit(self) -> float:
        """Millimetres per stage unit."""
        return self.meters_per_unit * 1000.0

    @property
    def ibug_numbered(self) -> bool:
        """Whether the key points may be read as the iBUG 68-point numbering (warpface.ibug): authored ids, all
        within 0-67 or iBUG's inner 51 and more with markers from 68 up beside them, or 68 key points without ids
        (in that order, as the contract says).
        """
        ids = self.keypoint_ids
        if ids is None or ibug.numbered_as_ibug(ids, np.ones(len(ids), bool)) is None:
            return False
        return self.keypoint_ids_authored or len(ids) == 68

    @property
    def frames(self) -> int:
        """T, the number of frames."""
        return len(self.times)

    def check_keypoints(self, ignore: np.ndarray | None = None) -> None:
        """Raise WarpfaceError when no key point is usable at the reference frame; warn about missing ones
        (except the columns in ``ignore``, left out on purpose).
        """
        if self.keypoints is None:
            raise WarpfaceError(f"{self.path}: no key points: the capture has no key-points prim"
                                + (" (detect them from its images first)" if self.views else ""))
        missing = ~np.isfinite(self.keypoints[self.reference]).all(1)
        if missing.all():
            raise WarpfaceError(f"{self.path}: {self.keypoints_prim} has no valid key point at the reference frame "
                                f"{self.times[self.reference]:g}")
        # a key point hidden in some frames (NaN, or confidence 0) is left out of those frames' deformation only
        hidden = ~np.isfinite(self.keypoints).all(2)
        hidden[self.reference] = False
        hidden[:, missing] = False
        if ignore is not None:
            missing[np.asarray(ignore)] = False
            hidden[:, np.asarray(ignore)] = False
        if missing.any():
            self.warnings.append(f"{self.keypoints_prim}: {int(missing.sum())} key point(s) missing at the reference "
                                 f"frame are not used")
        if hidden.any():
            t, k = np.argwhere(hidden)[0]
            ids = self.keypoint_ids if self.keypoint_ids is not None else np.arange(hidden.shape[1])
            self.warnings.append(f"{self.keypoints_prim}: {int(hidden.sum())} key point(s) hidden (NaN or confidence "
                                 f"0) in {int(hidden.any(1).sum())} frame(s), the first id {int(ids[k])} "
                                 f"at time {self.times[t]:g}: each is left out of the frames where it is hidden")
