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
if not _os.environ.get("WARPFACE_VERBOSE"):
    _wp.config.quiet = True
    _wp.config.log_level = 30   # warp.LOG_WARNING: no banner, no per-module load lines

from .capture import Capture, Topology, TrackResult
from .errors import WarpfaceError
from .settings import InsertionSettings, RBFSettings, RefineSettings, TrackSettings
from .track import track
from .retarget import TransferSettings
from .landmarks import LandmarkSettings, detect_keypoints
from .lift import LiftSettings
from .synth import ScannerSettings, synthesize

try:
    __version__ = _version("warpface")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+src"

__all__ = ["Capture", "Topology", "TrackResult", "WarpfaceError", "RBFSettings", "RefineSettings", "InsertionSettings", "TrackSettings",
           "track", "read_capture", "write_tracked", "transfer", "TransferSettings", "LandmarkSettings", "LiftSettings",
           "detect_keypoints", "ScannerSettings", "synthesize", "__version__"]


def read_capture(path: str, **kwargs) -> Capture:
    """Read a capture (see docs/usd-contract.md). Keywords: scan_prim, keypoints_prim, frames, reference_frame, detect.

    A capture with cameras and images but no key-points prim comes back with ``keypoints`` None: call
    :func:`detect_keypoints` (``track`` does it for you with default settings)."""
    from .usd import read_capture as _read
    return _read(path, **kwargs)


def write_tracked(path: str, result: TrackResult, capture: Capture, *, command: str = "warpface.write_tracked",
                  heatmap_max_mm: float = 2.0, layout: str = "single") -> None:
    """Write a tracking result as a DCC-ready point cache (see docs/usd-contract.md), atomically."""
    from .track import vertex_normals
    from .usd import write_tracked as _write
    normals = None
    if result.topology is not None:
        normals = vertex_normals(result.points, result.topology.triangles(), device=result.device)
    _write(path, result, capture, command=command, version=__version__, heatmap_max=heatmap_max_mm / capture.mm_per_unit,
           normals=normals, extra={"device": result.device, "referenceTime": repr(float(capture.times[capture.reference])),
                  "keypointsSource": capture.keypoints_prim},
           layout=layout)


def transfer(source: str, target: str, out: str | None = None, settings: TransferSettings | None = None, *,
             command: str = "warpface.transfer", quiet: bool = True):
    """Transfer the tracked motion in ``source`` (a ``warpface usd`` result) onto the face in ``target``.

    Returns (times (T,), points (T, V, 3) float32); writes /Transferred/face to ``out`` when given.
    quiet=False shows a progress bar on stderr."""
    import numpy as np
    from .track import vertex_normals
    from .retarget import transfer_motion
    from .usd import read_target, read_tracked, write_transferred
    from .capture import Topology
    s = settings or TransferSettings()
    src = read_tracked(source)
    tgt = read_target(target)
    tris = Topology(*tgt["topology"]).triangles() if tgt["topology"] is not None else None
    from .progress import Reporter
    pts = transfer_motion(src, tgt["points"], tgt["landmarks"], tgt["ids"], s, target_triangles=tris, what=target,
                          report=Reporter(quiet))
    if out is not None:
        normals = None
        if tgt["topology"] is not None:
            from .device import resolve_device
            normals = vertex_normals(pts, tris, device=resolve_device(s.device))
        import dataclasses, json
        write_transferred(out, pts, src["times"], tgt, src, inputs=(source, target), command=command,
                          version=__version__, parameters=json.dumps(dataclasses.asdict(s)), normals=normals)
    return src["times"], np.asarray(pts)
