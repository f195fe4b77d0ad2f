"""warpface: 4D facial-capture tracking and motion transfer on NVIDIA Warp, with OpenUSD I/O.

import warpface
run = warpface.track_file("capture.usdc", "tracked.usdc")          # what `warpface usd` does
cap = warpface.read_capture("capture.usdc")
result = warpface.track(cap, warpface.TrackSettings(device="cuda"))
warpface.write_tracked("tracked.usdc", result, cap)
"""
from __future__ import annotations

import os as _os
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

import warp as _wp

# Warp's start-up banner and per-module load lines would drown the CLI's own messages
if not _os.environ.get("WARPFACE_VERBOSE"):
    _wp.config.quiet = True
    _wp.config.log_level = 30   # warp.LOG_WARNING: no banner, no per-module load lines

from .capture import Capture  # noqa: E402
from .errors import WarpfaceError  # noqa: E402
from .geometry import Topology, UVSet  # noqa: E402
from .pipeline import TrackRun, track_file  # noqa: E402
from .scene import FaceMesh, TrackedScene  # noqa: E402
from .settings import (  # noqa: E402
    CaptureSettings,
    ColourFlowSettings,
    HeadMotionSettings,
    InsertionSettings,
    LandmarkSettings,
    LiftSettings,
    OutputSettings,
    PipelineSettings,
    RBFSettings,
    RegistrationSettings,
    ScannerSettings,
    TemplateSettings,
    TemporalSettings,
    TrackSettings,
    TransferSettings,
)
from .tracking import HeadMotion, IterationRecord, TrackedKeypoints, Tracker, TrackResult, track  # noqa: E402

# imported when first asked for: a tracking run with key points in its file needs neither detection (OpenCV and its
# kernels) nor the scanner, and `warpface usd` starts faster without them
_ON_DEMAND = {"detect_keypoints": "detection", "LandmarkReport": "detection", "synthesize": "synth",
              "colours_from_images": "colours"}


def __getattr__(name: str):
    if name in _ON_DEMAND:
        from importlib import import_module
        return getattr(import_module(f".{_ON_DEMAND[name]}", __name__), name)
    raise AttributeError(f"module 'warpface' has no attribute {name!r}")


try:
    __version__ = _version("warpface")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+src"

__all__ = ["Capture", "Topology", "UVSet", "TrackResult", "TrackedKeypoints", "HeadMotion", "IterationRecord",
           "TrackedScene", "FaceMesh", "TrackRun", "WarpfaceError", "Tracker", "LandmarkReport",
           "CaptureSettings", "HeadMotionSettings", "TemporalSettings", "RBFSettings", "InsertionSettings",
           "RegistrationSettings", "ColourFlowSettings", "TrackSettings", "LiftSettings", "LandmarkSettings",
           "TemplateSettings", "OutputSettings", "PipelineSettings", "TransferSettings", "ScannerSettings",
           "track", "track_file", "read_capture", "write_tracked", "detect_keypoints", "transfer", "transfer_file",
           "synthesize", "colours_from_images", "__version__"]


def read_capture(path: str, settings: CaptureSettings | None = None) -> Capture:
    """Read a capture (docs/usd-contract.md): the prims and frames of ``settings``.

    A capture with cameras and images but no key-points prim comes back with ``keypoints`` None:
    :func:`detect_keypoints` returns a copy with them (``track`` does it for you with default settings).
    """
    from .usd import read_capture as _read
    return _read(path, settings)


def write_tracked(path: str, result: TrackResult, capture: Capture, settings: OutputSettings | None = None, *,
                  command: str = "warpface.write_tracked") -> None:
    """Write a tracking result as a DCC-ready point cache (docs/usd-contract.md), atomically."""
    from .pipeline import write_result
    write_result(path, result, capture, PipelineSettings(output=settings or OutputSettings()), command=command)


def transfer(source: TrackedScene, target: FaceMesh, settings: TransferSettings | None = None, *,
             quiet: bool = True):
    """Transfer the tracked motion of ``source`` onto the face ``target``: points (T, V, 3) float32, stage units."""
    from .progress import Reporter
    from .transfer import transfer_motion
    return transfer_motion(source, target.points, target.landmarks, target.ids, settings,
                           target_triangles=target.triangles(), what="target", report=Reporter(quiet))


def transfer_file(source: str, target: str, out: str | None = None, settings: TransferSettings | None = None, *,
                  command: str = "warpface.transfer_file", quiet: bool = True):
    """Transfer the tracked motion in ``source`` (a ``warpface usd`` result) onto the face in ``target``.

    Returns (times (T,), points (T, V, 3) float32); writes /Transferred/face to ``out`` when given.
    quiet=False shows a progress bar on stderr.
    """
    import numpy as np

    from .device import resolve_device
    from .geometry import vertex_normals
    from .progress import Reporter
    from .settings import settings_json
    from .transfer import transfer_motion
    from .usd import read_target, read_tracked, write_transferred
    s = settings or TransferSettings()
    src = read_tracked(source)
    tgt = read_target(target)
    tris = tgt.triangles()
    pts = transfer_motion(src, tgt.points, tgt.landmarks, tgt.ids, s, target_triangles=tris, what=target,
                          report=Reporter(quiet))
    if out is not None:
        normals = vertex_normals(pts, tris, device=resolve_device(s.device)) if tris is not None else None
        write_transferred(out, pts, src.times, tgt, src, inputs=(source, target), command=command,
                          version=__version__, parameters=settings_json(s), normals=normals)
    return src.times, np.asarray(pts)
