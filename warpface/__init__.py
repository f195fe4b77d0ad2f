"""warpface: 4D facial-capture tracking and motion transfer on NVIDIA Warp, with OpenUSD I/O.

    import warpface
    cap = warpface.read_capture("capture.usdc")
    result = warpface.track(cap, warpface.TrackSettings(device="cuda"))
    warpface.write_tracked("tracked.usdc", result, cap)
"""
from __future__ import annotations

import os as _os
from importlib.metadata import PackageNotFoundError, version as _version

import warp as _wp

# Warp's start-up banner and per-module load lines would drown the CLI's own messages
_wp.config.quiet = not _os.environ.get("WARPFACE_VERBOSE")

from .capture import Capture, Topology, TrackResult
from .errors import WarpfaceError
from .settings import InsertionSettings, RBFSettings, TrackSettings
from .track import track

try:
    __version__ = _version("warpface")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+src"

__all__ = ["Capture", "Topology", "TrackResult", "WarpfaceError", "RBFSettings", "InsertionSettings", "TrackSettings",
           "track", "read_capture", "write_tracked", "__version__"]


def read_capture(path: str, **kwargs) -> Capture:
    """Read a capture (see docs/usd-contract.md). Keywords: scan_prim, keypoints_prim, frames, reference_frame."""
    from .usd import read_capture as _read
    return _read(path, **kwargs)


def write_tracked(path: str, result: TrackResult, capture: Capture, *, command: str = "warpface.write_tracked",
                  heatmap_max_mm: float = 2.0) -> None:
    """Write a tracking result as a DCC-ready point cache (see docs/usd-contract.md), atomically."""
    from .track import vertex_normals
    from .usd import write_tracked as _write
    normals = None
    if result.topology is not None:
        normals = vertex_normals(result.points, result.topology.triangles(), device=result.device)
    _write(path, result, capture, command=command, version=__version__, heatmap_max=heatmap_max_mm / capture.mm_per_unit,
           normals=normals, extra={"device": result.device, "referenceTime": repr(float(capture.times[capture.reference]))})
