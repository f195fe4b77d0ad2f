"""In-memory capture and tracking result, independent of USD."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Capture", "Topology", "TrackResult"]


@dataclass
class Topology:
    """Mesh topology in USD order: counts (F,) int32, indices (sum counts,) int32."""

    counts: np.ndarray
    indices: np.ndarray

    def triangles(self) -> np.ndarray:
        """Fan triangulation (F', 3) int64 of every polygon."""
        counts = self.counts.astype(np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        tris = []
        for k in range(3, int(counts.max(initial=3)) + 1):
            sel = starts[counts == k]
            for j in range(1, k - 1):
                tris.append(np.stack([self.indices[sel], self.indices[sel + j], self.indices[sel + j + 1]], 1))
        return np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64)


@dataclass
class Capture:
    """A time-sampled face capture.

    times:      (T,) float64 authored time codes, ascending.
    scans:      T arrays (n_t, 3) float32, stage units; the point count may differ per frame.
    keypoints:  (T, K, 3) float32; NaN where a key point is missing in a frame. None until detected when the
                capture has cameras with images instead of a key-points prim (warpface.detect_keypoints).
    keypoint_ids: (K,) int64. keypoint_names: K strings or None. keypoint_confidence: (T, K) float32 or None.
    views:      the cameras with images (warpface.cameras.View), or an empty list.
    reference:  index into ``times`` of the frame whose points are tracked.
    topology:   the reference frame's mesh topology, or None for a point cloud.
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

    @property
    def mm_per_unit(self) -> float:
        return self.meters_per_unit * 1000.0

    @property
    def frames(self) -> int:
        return len(self.times)

    def check_keypoints(self, ignore: np.ndarray | None = None) -> None:
        """Raise WarpfaceError when no key point is usable at the reference frame; warn about missing ones
        (except the columns in ``ignore``, left out on purpose)."""
        from .errors import WarpfaceError
        if self.keypoints is None:
            raise WarpfaceError(f"{self.path}: no key points: the capture has no key-points prim"
                                + (" (detect them from its images first)" if self.views else ""))
        missing = ~np.isfinite(self.keypoints[self.reference]).all(1)
        if missing.all():
            raise WarpfaceError(f"{self.path}: {self.keypoints_prim} has no valid key point at the reference frame "
                                f"{self.times[self.reference]:g}")
        if ignore is not None:
            missing[np.asarray(ignore)] = False
        if missing.any():
            self.warnings.append(f"{self.keypoints_prim}: {int(missing.sum())} key point(s) missing at the reference "
                                 f"frame are not used")


@dataclass
class TrackResult:
    """The reference frame's points followed through every frame.

    points:   (T, N, 3) float32 stage units; N is the reference frame's point count, in its order.
    error:    (T, N) float32 distance to the nearest scan point of each frame, stage units.
    keypoints: (T, M, 3) float32 positions of the key points used; keypoint_ids (M,) int64;
    keypoint_origin: M strings, 'landmark' or 'added'. keypoint_valid (T, M) bool.
    iterations: one dict per iteration: mean_mm, rmse_mm, keypoints, seconds.
    head_rotation (T, 3, 3), head_translation (T, 3): the rigid head motion, x_t = R_t x_ref + t_t (or None).
    keypoint_confidence (T, M) float32: 0 where not used; detected landmarks carry their lifting confidence, other
    used key points 1 (None: keypoint_valid as 0/1).
    carried (T, V, 3), carried_error (T, V): extra points that followed the same deformation (track(carry=...)).
    uvs: the texture coordinates to write with a template's topology: dict(values (U, 2) float32, indices (I,) int32
    or None, interpolation 'vertex' | 'faceVarying'), or None.
    """

    times: np.ndarray
    points: np.ndarray
    error: np.ndarray
    keypoints: np.ndarray
    keypoint_ids: np.ndarray
    keypoint_origin: list
    keypoint_valid: np.ndarray
    iterations: list
    topology: Topology | None
    settings_json: str
    device: str
    seconds: float = 0.0
    head_rotation: np.ndarray | None = None
    head_translation: np.ndarray | None = None
    keypoint_confidence: np.ndarray | None = None
    carried: np.ndarray | None = None
    carried_error: np.ndarray | None = None
    uvs: dict | None = None
