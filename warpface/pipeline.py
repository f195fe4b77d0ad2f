"""One `warpface usd` run, file to file: read the capture, detect key points where it has none, track, place a
template, write the point cache. The command line and :func:`warpface.track_file` both run this.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass

from .device import peak_device_bytes, resolve_device
from .gaps import fill_skipped_frames
from .geometry import vertex_normals
from .progress import Reporter
from .settings import PipelineSettings, settings_json
from .tracking import Tracker, TrackResult

__all__ = ["TrackRun", "track_file", "track_capture", "write_result", "provenance_extra"]


@dataclass(frozen=True, eq=False)
class TrackRun:
    """What a :func:`track_file` run did: the result, the capture it tracked, the landmark detection's summary (or
    None), the warnings, and its timings (s).
    """

    result: TrackResult
    capture: object
    landmarks: str | None
    warnings: list
    read_seconds: float
    track_seconds: float
    write_seconds: float
    seconds: float

    def summary(self, input: str, output: str) -> dict:
        """The run as a JSON-ready dict (``--report``)."""
        r = self.result
        last = r.final_record()
        return dict(input=input, output=output, frames=int(len(r.times)), points=int(r.points.shape[1]),
                    keypoints=int(r.keypoints.count), added=int(sum(o == "added" for o in r.keypoints.origin)),
                    mean_mm=last.mean_mm, rmse_mm=last.rmse_mm, device=r.device, seconds=round(self.seconds, 2),
                    read_seconds=round(self.read_seconds, 2), track_seconds=round(self.track_seconds, 2),
                    write_seconds=round(self.write_seconds, 2), peak_device_bytes=peak_device_bytes(r.device),
                    iterations=[row.to_dict() for row in r.iterations], warnings=list(self.warnings),
                    landmarks=self.landmarks, notes=list(r.notes))


def track_file(input: str, output: str, settings: PipelineSettings | None = None, *, quiet: bool = True,
               command: str | None = None) -> TrackRun:
    """Track the capture in ``input`` and write the point cache to ``output`` (docs/usd-contract.md).

    settings: what to read, how to detect, track, place a template and write (:class:`PipelineSettings`).
    command: the command line recorded in the output's provenance (default: this call). Raises WarpfaceError
    with a one-line message naming the file on bad input; writes nothing then.
    """
    from .usd.stage import check_output_path
    s = settings or PipelineSettings()
    report = Reporter(quiet)
    check_output_path(output, input, *([s.template.path] if s.template.path else []))
    run = track_capture(input, s, report=report)
    t1 = time.perf_counter()
    with report.bar(1, "writing point cache") as bar:
        write_result(output, run.result, run.capture, s,
                     command=command or f"warpface.track_file({input!r}, {output!r})",
                     extra=provenance_extra(input, s, run.landmarks))
        bar.update()
    run = dataclasses.replace(run, write_seconds=time.perf_counter() - t1, seconds=run.seconds + time.perf_counter() - t1)
    _side_outputs(run, s, input, output)
    return run


def track_capture(input: str, settings: PipelineSettings, *, report: Reporter) -> TrackRun:
    """Everything of :func:`track_file` but the writing: read ``input``, detect key points where asked, track,
    carry the template, fill the frames that could not be tracked. Returns the run (write_seconds 0).
    """
    from .usd import read_capture, read_target
    s = settings
    tmpl = s.template
    t0 = time.perf_counter()
    lm = s.landmarks
    with report.bar(1, "reading capture") as bar:
        cap = read_capture(input, s.capture, detect=bool(lm.backend) and not lm.scan_views,
                           scan_only=lm.scan_views > 0)
        bar.update()
    for w in cap.warnings:
        report.warn(w)
    device = resolve_device(s.track.device)
    n_warn = len(cap.warnings)
    detected = None
    if cap.keypoints is None:
        from .detection import ensure_keypoints
        cap, detected = ensure_keypoints(cap, lm, device=device, report=report)
    summary = detected.summary() if detected is not None else None
    if detected is not None:
        for w in cap.warnings[n_warn:]:
            report.warn(w)
        report.info(f"warpface: {summary}")
    if s.capture.colours == "images":
        from .colours import colours_from_images
        with report.bar(1, "colours from the images") as bar:
            cap = dataclasses.replace(cap, colours=colours_from_images(cap, device=device))
            bar.update()
    t_read = time.perf_counter() - t0
    tracker = Tracker(cap, s.track, report=report)
    fitted = None
    if tmpl.path:
        from .template import carry_template, fit_template
        face = read_target(tmpl.path).in_units(cap.meters_per_unit)
        fitted = fit_template(cap, face, tmpl, device=tracker.device, seed=s.track.seed, report=report)
    result = tracker.run()
    if fitted is not None:
        result = carry_template(tracker, result, fitted, tmpl, report=report)
    result = fill_skipped_frames(result, cap)
    return TrackRun(result=result, capture=cap, landmarks=summary, warnings=list(cap.warnings), read_seconds=t_read,
                    track_seconds=result.seconds, write_seconds=0.0, seconds=time.perf_counter() - t0)


def provenance_extra(input: str, settings: PipelineSettings, landmarks: str | None = None) -> dict:
    """The provenance a run records besides its settings: the input (path, size and modification time, so that a
    batch can tell a finished output from a stale one), the whole pipeline's settings, the template, the landmark
    detection's summary.
    """
    st = os.stat(input)
    return {"input": os.path.abspath(input), "inputStat": f"{st.st_size}:{st.st_mtime_ns}",
            "pipeline": settings_json(_job_settings(settings)),
            **({"landmarks": landmarks} if landmarks else {}),
            **({"template": os.path.abspath(settings.template.path)} if settings.template.path else {})}


def _job_settings(s: PipelineSettings) -> PipelineSettings:
    """The settings that decide an output's contents (not where its side files go)."""
    out = dataclasses.replace(s.output, report=None, plot=None)
    tmpl = dataclasses.replace(s.template, path=os.path.abspath(s.template.path) if s.template.path else None)
    return dataclasses.replace(s, output=out, template=tmpl)


def write_result(path: str, result: TrackResult, capture, settings: PipelineSettings | None = None, *,
                 command: str, extra: dict | None = None) -> None:
    """Write a result with its normals (a Mesh's) and provenance, as ``settings.output`` says."""
    from . import __version__
    from .usd import write_tracked
    out = (settings or PipelineSettings()).output
    normals = None
    if result.topology is not None:
        normals = vertex_normals(result.points, result.topology.triangles(), device=result.device)
    write_tracked(path, result, capture, command=command, version=__version__,
                  heatmap_max=out.heatmap_max_mm / capture.mm_per_unit, normals=normals,
                  extra={"device": result.device, "referenceTime": repr(float(capture.times[capture.reference])),
                         "keypointsSource": capture.keypoints_prim, "notes": "\n".join(result.notes), **(extra or {})},
                  layout=out.layout, include_scan=out.include_scan)


def _side_outputs(run: TrackRun, s: PipelineSettings, input: str, output: str) -> None:
    """The JSON report and the convergence plot, when asked for."""
    if s.output.report:
        tmp = f"{s.output.report}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            f.write(json.dumps(run.summary(input, output), indent=2))
        os.replace(tmp, s.output.report)
    if s.output.plot:
        from .plots import convergence_plot
        convergence_plot(run.result.iterations, s.output.plot)
