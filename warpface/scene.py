"""What the readers return: a tracked result read back from USD, and a static face with landmarks (a transfer
target or a template mesh). Plain records, independent of USD.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from .geometry import Topology, UVSet
from .tracking import HeadMotion, TrackedKeypoints

__all__ = ["TrackedScene", "FaceMesh"]


@dataclass(frozen=True, eq=False)
class TrackedScene:
    """A ``warpface usd`` result (warpface.usd.read_tracked).

    times (T,) float64; points (T, N, 3) float32 stage units; topology (a Mesh's) or None; keypoints (their
    confidence is 1 where used when the file has none); reference_time: the tracked reference frame's time code;
    head: the rigid head motion (/Tracked/head) or None; error (T, N) float32 or None; iterations: the convergence
    log (IterationRecord); provenance: customLayerData['warpface'] as strings; stage metadata.
    """

    times: np.ndarray
    points: np.ndarray
    topology: Topology | None
    keypoints: TrackedKeypoints
    reference_time: float
    head: HeadMotion | None = None
    error: np.ndarray | None = None
    iterations: list = field(default_factory=list)
    provenance: dict = field(default_factory=dict)
    meters_per_unit: float = 0.01
    up_axis: str = "Y"
    time_codes_per_second: float = 24.0
    frames_per_second: float = 24.0

    @property
    def reference(self) -> int:
        """Index into ``times`` of the reference frame."""
        return int(np.argmin(np.abs(self.times - self.reference_time)))

    def triangles(self) -> np.ndarray | None:
        """(F, 3) int64 triangles of the face, or None for points."""
        return None if self.topology is None else self.topology.triangles()


@dataclass(frozen=True, eq=False)
class FaceMesh:
    """A static face with landmarks (warpface.usd.read_target): a transfer target or a template mesh.

    points (V, 3) float32 and landmarks (L, 3) float32 in stage units, ids (L,) int64 (matching a capture's key
    points), topology (a Mesh's) or None for points, uvs or None, meters_per_unit.
    """

    points: np.ndarray
    landmarks: np.ndarray
    ids: np.ndarray
    topology: Topology | None = None
    uvs: UVSet | None = None
    meters_per_unit: float = 0.01

    def in_units(self, meters_per_unit: float) -> FaceMesh:
        """The same face in another stage's units."""
        scale = self.meters_per_unit / meters_per_unit
        if abs(scale - 1.0) <= 1e-9:
            return self
        return dataclasses.replace(self, points=self.points * scale, landmarks=self.landmarks * scale,
                                   meters_per_unit=meters_per_unit)

    def triangles(self) -> np.ndarray | None:
        """(F, 3) int64 triangles, or None for points."""
        return None if self.topology is None else self.topology.triangles()
