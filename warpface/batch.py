"""Many captures, and long ones, on Ray: one task per capture (or per frame window), one GPU per task.

:func:`track_many` tracks a list of :class:`BatchRow` into an output folder: the workers read their captures
themselves (paths travel, not arrays), write ``OUTDIR/NAME.usdc`` through the same temporary-file-and-rename as
``warpface usd`` and return a :class:`BatchRecord`. An output whose provenance matches its row's input and
settings is skipped, so a killed batch resumes where it stopped; a capture that fails becomes an error record; a
worker that dies is retried by Ray. :func:`track_windows` splits one long capture into overlapping frame windows
that share the reference frame, tracks each as its own task and cross-fades the results over each overlap.

Ray (``pip install 'warpface[ray]'``) is imported here only. Without ``address`` a local instance is started for
the call and stopped after it; ``address='auto'`` or ``'ray://HOST:10001'`` joins a running cluster.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import glob
import json
import os
import socket
import time
from dataclasses import dataclass

import numpy as np

from .errors import WarpfaceError
from .progress import Reporter
from .settings import PipelineSettings
from .tracking import IterationRecord, TrackedKeypoints, TrackResult

__all__ = ["BatchRow", "BatchRecord", "WindowPlan", "read_rows", "track_many", "track_windows", "split_windows",
           "plan_windows", "stitch_windows", "seam_motion", "DEFAULT_OVERLAP"]

DEFAULT_OVERLAP = 8
# frames on each side of the reference that every window also tracks: the reference frame's key points are
# low-passed with their neighbours in time (they are K^0, which every frame's displacement is measured from), and a
# window without those neighbours would measure all of its frames from a noisier K^0
REFERENCE_CONTEXT = 6
# a test hook: with this set to a folder, each task's first attempt leaves a marker there and kills its worker
# process (os._exit), as a lost node would; Ray then retries it
FAULT_ENV = "WARPFACE_BATCH_FAULT"
ROW_KEYS = ("input", "output", "template", "frames", "reference_frame")


@dataclass(frozen=True)
class BatchRow:
    """One capture of a batch: its input path, the output's name (``NAME.usdc`` in the output folder), and the
    options it overrides (a template mesh, a FrameSpec, a reference time code; None: the batch's).
    """

    input: str
    output: str
    template: str | None = None
    frames: str | None = None
    reference_frame: float | None = None

    def settings(self, base: PipelineSettings) -> PipelineSettings:
        """The batch's settings with this row's overrides."""
        cap = dataclasses.replace(base.capture, **{k: getattr(self, k) for k in ("frames", "reference_frame")
                                                   if getattr(self, k) is not None})
        tmpl = base.template if self.template is None else dataclasses.replace(base.template, path=self.template)
        return dataclasses.replace(base, capture=cap, template=tmpl)


@dataclass(frozen=True)
class BatchRecord:
    """What became of one row: status 'tracked', 'skipped' (its output was already there and current) or
    'failed' (error says why); frames, seconds, the final mean error (mm), insertion iterations, the device and
    the node that ran it (None where it did not run); windows: how many frame windows it was split into (0: none).
    """

    input: str
    output: str
    status: str
    frames: int | None = None
    seconds: float | None = None
    mean_mm: float | None = None
    iterations: int | None = None
    device: str | None = None
    node: str | None = None
    windows: int = 0
    error: str | None = None

    def to_dict(self) -> dict:
        """JSON-ready."""
        return dataclasses.asdict(self)


# -- rows --------------------------------------------------------------------------------------------------------

def read_rows(inputs: list[str]) -> list[BatchRow]:
    """Rows from capture paths, globs and manifests (``.json``: a list of objects; ``.csv``: a header row), whose
    keys are ROW_KEYS (``input`` required; ``output`` defaults to the input's stem). Paths in a manifest are
    relative to it. Raises WarpfaceError on a manifest it cannot read, a glob that matches nothing, or two rows with
    the same output name.
    """
    rows: list[BatchRow] = []
    for item in inputs:
        low = item.lower()
        if low.endswith((".json", ".csv")):
            rows += _manifest(item)
        elif any(c in item for c in "*?["):
            hits = sorted(glob.glob(item))
            if not hits:
                raise WarpfaceError(f"{item}: matches no file")
            rows += [_row({"input": h}, item) for h in hits]
        else:
            rows.append(_row({"input": item}, item))
    seen: dict[str, str] = {}
    for r in rows:
        if r.output in seen:
            raise WarpfaceError(f"{r.input}: output name {r.output!r} is also {seen[r.output]}'s; give one of them "
                                f"another 'output' in a manifest")
        seen[r.output] = r.input
    return rows


def _manifest(path: str) -> list[BatchRow]:
    base = os.path.dirname(os.path.abspath(path))
    try:
        with open(path, newline="") as f:
            if path.lower().endswith(".json"):
                data = json.load(f)
                if not isinstance(data, list) or not all(isinstance(d, dict) for d in data):
                    raise WarpfaceError(f"{path}: expected a JSON list of objects with an 'input' each")
            else:
                data = [{k: v for k, v in d.items() if v not in (None, "")} for d in csv.DictReader(f)]
    except OSError as e:
        raise WarpfaceError(f"{path}: cannot read the manifest ({e.strerror})") from None
    except (ValueError, csv.Error) as e:
        raise WarpfaceError(f"{path}: not a valid manifest ({str(e).splitlines()[0]})") from None
    rows = []
    for i, d in enumerate(data):
        unknown = sorted(set(d) - set(ROW_KEYS))
        if unknown or "input" not in d:
            raise WarpfaceError(f"{path}: row {i + 1}: expected keys {', '.join(ROW_KEYS)} ('input' required), "
                                f"found {', '.join(sorted(d)) or 'none'}")
        for k in ("input", "template"):
            if d.get(k):
                d[k] = os.path.normpath(os.path.join(base, d[k]))
        rows.append(_row(d, f"{path}: row {i + 1}"))
    return rows


def _row(d: dict, where: str) -> BatchRow:
    name = d.get("output") or os.path.splitext(os.path.basename(d["input"]))[0]
    name = os.path.splitext(name)[0] if name.lower().endswith((".usd", ".usdc", ".usda")) else name
    ref = d.get("reference_frame")
    try:
        ref = None if ref is None else float(ref)
    except ValueError:
        raise WarpfaceError(f"{where}: reference_frame must be a time code, found {ref!r}") from None
    return BatchRow(input=d["input"], output=name, template=d.get("template"), frames=d.get("frames"),
                    reference_frame=ref)


def _is_current(path: str, row: BatchRow, settings: PipelineSettings) -> bool:
    """Whether ``path`` exists and its provenance says it came from this row's input and settings."""
    if not os.path.exists(path):
        return False
    from .pipeline import provenance_extra
    from .usd import read_tracked
    try:
        prov = read_tracked(path).provenance
        want = provenance_extra(row.input, settings)
    except (WarpfaceError, OSError):
        return False
    return all(prov.get(k) == want[k] for k in ("input", "inputStat", "pipeline"))


# -- tasks -------------------------------------------------------------------------------------------------------

def _fault_once(fault_dir: str | None, key: str) -> None:
    if fault_dir:
        marker = os.path.join(fault_dir, key.replace(os.sep, "_") + ".attempted")
        if not os.path.exists(marker):
            open(marker, "w").close()
            os._exit(3)


def _capture_task(row: BatchRow, settings: PipelineSettings, output: str, command: str,
                  fault_dir: str | None) -> dict:
    """A worker: track one capture into ``output``. An application error comes back as a failed record (Ray does
    not retry it); only a dead worker is retried.
    """
    _fault_once(fault_dir, row.output)
    t0 = time.perf_counter()
    try:
        from .pipeline import track_file
        run = track_file(row.input, output, settings, quiet=True, command=command)
    except WarpfaceError as e:
        return BatchRecord(input=row.input, output=output, status="failed", node=socket.gethostname(),
                           error=str(e)).to_dict()
    r = run.result
    return BatchRecord(input=row.input, output=output, status="tracked", frames=len(r.times),
                       seconds=round(time.perf_counter() - t0, 2), mean_mm=round(r.final_record().mean_mm, 4),
                       iterations=_insertions(r.iterations), device=r.device, node=socket.gethostname()).to_dict()


def _window_task(path: str, settings: PipelineSettings, frames: str, fault_dir: str | None, key: str):
    """A worker: track one frame window (a FrameSpec that names the reference frame too) of the capture; returns
    (TrackResult, seconds, node), or (None, error text, node) on an application error.
    """
    _fault_once(fault_dir, key)
    t0 = time.perf_counter()
    try:
        from .pipeline import track_capture
        s = dataclasses.replace(settings, capture=dataclasses.replace(settings.capture, frames=frames))
        run = track_capture(path, s, report=Reporter(True))
    except WarpfaceError as e:
        return None, str(e), socket.gethostname()
    return run.result, time.perf_counter() - t0, socket.gethostname()


def _insertions(records) -> int:
    return sum(1 for r in records if r.stage is None and r.iteration > 0 and not r.rejected)


@contextlib.contextmanager
def _ray(address: str | None, workers: int | None):
    """A Ray connection: a local instance started (and stopped) here without ``address``, else the cluster's."""
    try:
        import ray
    except ImportError:
        raise WarpfaceError("Ray is not installed: pip install 'warpface[ray]'") from None
    started = False
    if not ray.is_initialized():
        kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=True, logging_level="ERROR")
        if address:
            ray.init(address=address, **kw)
        else:
            ray.init(num_cpus=workers or os.cpu_count(), **kw)
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _resources(settings: PipelineSettings) -> tuple[PipelineSettings, dict]:
    """The task's Ray resources: one GPU when the run is on CUDA (the worker sees its own GPU as cuda:0), else one
    CPU (Warp's CPU kernels and the pinned BLAS run on one thread).
    """
    dev = settings.track.device
    if dev is None:
        from .device import resolve_device
        dev = resolve_device(None)
    if dev.startswith("cuda"):
        return dataclasses.replace(settings, track=dataclasses.replace(settings.track, device="cuda")), \
            dict(num_gpus=1, num_cpus=1)
    return settings, dict(num_cpus=1)


# -- a batch -----------------------------------------------------------------------------------------------------

def track_many(rows: list[BatchRow], settings: PipelineSettings | None = None, outdir: str = ".", *,
               address: str | None = None, workers: int | None = None, retries: int = 2, force: bool = False,
               window: int | None = None, overlap: int = DEFAULT_OVERLAP, quiet: bool = True,
               command: str = "warpface.batch.track_many") -> list[BatchRecord]:
    """Track every row into ``outdir/NAME.usdc``, one Ray task per capture (or per frame window with ``window``).

    settings: the options of every row, which a row's own override. address: None for a local Ray instance (at most
    ``workers`` tasks at once), 'auto' or 'ray://HOST:PORT' for a cluster. retries: how often Ray reruns a task
    whose worker died. force: recompute outputs that are already current. Returns one record per row, in row order,
    and writes them to ``outdir/batch.json``.
    """
    base = settings or PipelineSettings()
    os.makedirs(outdir, exist_ok=True)
    report = Reporter(quiet)
    fault_dir = os.environ.get(FAULT_ENV)
    records: dict[int, BatchRecord] = {}
    todo = []
    for i, row in enumerate(rows):
        out = os.path.join(outdir, row.output + ".usdc")
        s = row.settings(base)
        if not force and _is_current(out, row, s):
            records[i] = BatchRecord(input=row.input, output=out, status="skipped")
        else:
            todo.append((i, row, s, out))
    if todo:
        with _ray(address, workers) as ray:
            _run(ray, todo, records, report, fault_dir, retries, window, overlap, command)
    result = [records[i] for i in range(len(rows))]
    _write_json(os.path.join(outdir, "batch.json"), [r.to_dict() for r in result])
    return result


def _run(ray, todo, records, report, fault_dir, retries, window, overlap, command) -> None:
    """Submit the rows' tasks, and collect them as they finish (a window row once all its windows have)."""
    cap_task = ray.remote(_capture_task)
    win_task = ray.remote(_window_task)
    pending: dict = {}          # ObjectRef -> (row index, window index or None)
    where = {i: (row, out) for i, row, _, out in todo}
    windows: dict = {}          # row index -> (row, settings, out, plan, results)
    for i, row, s, out in todo:
        s, res = _resources(s)
        opts = dict(max_retries=retries, retry_exceptions=False, **res)
        plan = plan_windows(row.input, s, window, overlap) if window else None
        if plan is None:
            pending[cap_task.options(**opts).remote(row, s, out, command, fault_dir)] = (i, None)
            continue
        windows[i] = (row, s, out, plan, [None] * len(plan.spans), time.perf_counter())
        for w, spec in enumerate(plan.specs):
            pending[win_task.options(**opts).remote(row.input, s, spec, fault_dir, f"{row.output}.w{w}")] = (i, w)
    with report.bar(len(todo), "captures") as bar:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            i, w = pending.pop(done[0])
            row, out = where[i]
            try:
                value = ray.get(done[0])
            except Exception as e:  # noqa: BLE001 - a task that died past its retries is this row's error
                value = e
            if w is None:
                records[i] = BatchRecord(**value) if isinstance(value, dict) else BatchRecord(
                    input=row.input, output=out, status="failed", error=_died(value))
                bar.update()
                continue
            rec = windows[i]
            rec[4][w] = value if not isinstance(value, Exception) else (None, _died(value), None)
            if all(x is not None for x in rec[4]):
                records[i] = _finish_windows(rec, command)
                bar.update()
    for i, r in records.items():
        if r.status == "failed":
            report.warn(r.error)


def _died(e: Exception) -> str:
    return f"its worker died {type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}".strip()


# -- windows -----------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class WindowPlan:
    """One capture's windows: its selected time codes (T,), the reference time code, each window's [start, end)
    into them, and each window's FrameSpec (its frames, and the reference frame with REFERENCE_CONTEXT frames on
    either side, which it tracks but does not output).
    """

    times: np.ndarray
    reference: float
    spans: list
    specs: list


def split_windows(count: int, window: int, overlap: int) -> list[tuple[int, int]]:
    """[start, end) spans of ``window`` frames over ``count`` frames, each overlapping the next by ``overlap``; the
    last may be shorter (but never holds only overlap). One span when count <= window.
    """
    if window < 2:
        raise WarpfaceError(f"--window must be at least 2 frames, found {window}")
    if not 0 <= overlap < window:
        raise WarpfaceError(f"--overlap must be at least 0 and below --window ({window}), found {overlap}")
    spans, a = [], 0
    while True:
        b = min(a + window, count)
        spans.append((a, b))
        if b >= count:
            return spans
        a = b - overlap


def plan_windows(path: str, settings: PipelineSettings, window: int, overlap: int) -> WindowPlan | None:
    """The windows of capture ``path`` (the frames ``settings.capture`` selects); None when one window holds all."""
    from .usd import capture_times
    times, ref = capture_times(path, settings.capture)
    spans = split_windows(len(times), window, overlap)
    if len(spans) == 1:
        return None
    r = int(np.argmin(np.abs(times - ref)))
    context = times[max(r - REFERENCE_CONTEXT, 0):r + REFERENCE_CONTEXT + 1]
    specs = [",".join(repr(float(t)) for t in np.union1d(times[a:b], context)) for a, b in spans]
    return WindowPlan(times=times, reference=ref, spans=spans, specs=specs)


def stitch_windows(plan: WindowPlan, results: list[TrackResult]) -> TrackResult:
    """One result over ``plan.times`` from each window's result (the same reference points in all), cross-faded
    linearly over each overlap: at an overlap's k-th frame of K the later window weighs (k + 1) / (K + 1).
    The key points of all windows are kept (a window's added key points are not valid outside it); the head
    motion is blended and re-orthonormalised; the convergence log is the first window's (the written output's is
    one row of the stitched error, with each window's log in its provenance).
    """
    T = len(plan.times)
    first = results[0]
    N = first.points.shape[1]
    points = np.zeros((T, N, 3), np.float64)
    error = np.zeros((T, N), np.float64)
    weight = np.zeros(T, np.float64)
    rot = np.zeros((T, 3, 3)) if first.head is not None else None
    trans = np.zeros((T, 3)) if first.head is not None else None
    tracked = np.ones(T, bool)
    for w, ((a, b), r) in enumerate(zip(plan.spans, results)):
        ramp = np.ones(b - a)
        if w > 0:                                   # fade in over the overlap with the previous window
            k = plan.spans[w - 1][1] - a
            ramp[:k] = np.arange(1, k + 1) / (k + 1)
        if w + 1 < len(plan.spans):                 # fade out over the overlap with the next
            k = b - plan.spans[w + 1][0]
            ramp[b - a - k:] = 1.0 - np.arange(1, k + 1) / (k + 1)
        rows = _rows_of(r.times, plan.times[a:b])
        points[a:b] += ramp[:, None, None] * r.points[rows]
        error[a:b] += ramp[:, None] * np.nan_to_num(r.error[rows], nan=0.0)
        weight[a:b] += ramp
        if rot is not None and r.head is not None:
            rot[a:b] += ramp[:, None, None] * r.head.rotation[rows]
            trans[a:b] += ramp[:, None] * r.head.translation[rows]
        if r.tracked is not None:
            tracked[a:b] &= r.tracked[rows]
    points /= weight[:, None, None]
    error /= weight[:, None]
    head = None
    if rot is not None:
        from .tracking import HeadMotion
        u, _, vt = np.linalg.svd(rot)
        head = HeadMotion(rotation=u @ vt, translation=trans / weight[:, None])
    return dataclasses.replace(
        first, times=plan.times.copy(), points=points.astype(np.float32), error=error.astype(np.float32),
        keypoints=_stitch_keypoints(plan, results), head=head, tracked=None if tracked.all() else tracked,
        iterations=first.iterations, seconds=float(sum(r.seconds for r in results)),
        notes=list(first.notes) + [f"frame windows: {len(results)} of up to {max(b - a for a, b in plan.spans)} "
                                   f"frames, cross-faded over the overlaps"])


def seam_motion(plan: WindowPlan, results: list[TrackResult], stitched: TrackResult) -> list[dict]:
    """How smooth each seam is: the stitched points' largest frame-to-frame motion (mean over points, stage
    units) over the overlap and the steps into and out of it, against the largest frame-to-frame motion inside
    either neighbouring window's own result. One dict per seam: frames [first, last] time code, stitched,
    windows, ratio (stitched / windows; at most 1.1 is seamless).
    """
    def steps(P):
        return np.linalg.norm(np.diff(P.astype(np.float64), axis=0), axis=-1).mean(1)

    out = []
    for w in range(len(plan.spans) - 1):
        a, b = plan.spans[w + 1][0], plan.spans[w][1]
        lo, hi = max(a - 1, 0), min(b + 1, len(plan.times))
        inside = [steps(r.points[_rows_of(r.times, plan.times[x:y])]).max()
                  for (x, y), r in ((plan.spans[w], results[w]), (plan.spans[w + 1], results[w + 1]))]
        st = float(steps(stitched.points[lo:hi]).max())
        out.append(dict(frames=[float(plan.times[a]), float(plan.times[b - 1])], stitched=st,
                        windows=float(max(inside)), ratio=st / max(float(max(inside)), 1e-12)))
    return out


def _rows_of(times: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    idx = np.searchsorted(times, wanted)
    idx = np.clip(idx, 0, len(times) - 1)
    if not np.allclose(times[idx], wanted, atol=1e-6):
        raise WarpfaceError("a frame window's result lacks some of its frames")
    return idx


def _stitch_keypoints(plan: WindowPlan, results: list[TrackResult]) -> TrackedKeypoints:
    """All windows' key points over all frames: a landmark is one column (its id), each window's added key points
    are columns of their own (fresh ids after the landmarks'); outside its window a column holds its nearest frame's
    position with valid False and confidence 0.
    """
    T = len(plan.times)
    cols: dict = {}
    next_id = 1 + max(int(r.keypoints.ids.max(initial=-1)) for r in results)
    for w, ((a, b), r) in enumerate(zip(plan.spans, results)):
        rows = _rows_of(r.times, plan.times[a:b])
        lo = a if w == 0 else a + (plan.spans[w - 1][1] - a + 1) // 2       # the frames this window owns
        hi = b if w + 1 == len(plan.spans) else b - (b - plan.spans[w + 1][0]) // 2
        kp = r.keypoints
        for m in range(kp.count):
            key = ("landmark", int(kp.ids[m])) if kp.origin[m] == "landmark" else ("added", w, m)
            if key not in cols:
                cid = int(kp.ids[m]) if key[0] == "landmark" else next_id
                next_id += key[0] != "landmark"
                cols[key] = dict(id=cid, origin=kp.origin[m], pos=np.full((T, 3), np.nan, np.float32),
                                 valid=np.zeros(T, bool), conf=np.zeros(T, np.float32))
            c = cols[key]
            own = slice(lo - a, hi - a)
            c["pos"][lo:hi] = kp.positions[rows][own, m]
            c["valid"][lo:hi] = kp.valid[rows][own, m]
            c["conf"][lo:hi] = kp.confidence[rows][own, m]
    pos = np.stack([c["pos"] for c in cols.values()], axis=1)
    for m in range(pos.shape[1]):                   # hold the nearest known position outside the column's window
        known = np.flatnonzero(np.isfinite(pos[:, m, 0]))
        near = known[np.clip(np.searchsorted(known, np.arange(T)), 0, len(known) - 1)]
        prev = known[np.clip(np.searchsorted(known, np.arange(T)) - 1, 0, len(known) - 1)]
        pick = np.where(np.abs(prev - np.arange(T)) < np.abs(near - np.arange(T)), prev, near)
        pos[:, m] = pos[pick, m]
    return TrackedKeypoints(positions=pos, ids=np.array([c["id"] for c in cols.values()], np.int64),
                            origin=[c["origin"] for c in cols.values()],
                            valid=np.stack([c["valid"] for c in cols.values()], axis=1),
                            confidence=np.stack([c["conf"] for c in cols.values()], axis=1))


def _finish_windows(rec, command: str) -> BatchRecord:
    """Stitch a row's finished windows and write its output (in the driver)."""
    row, s, out, plan, parts, t0 = rec
    bad = [p for p in parts if p[0] is None]
    if bad:
        return BatchRecord(input=row.input, output=out, status="failed", windows=len(parts), error=bad[0][1])
    try:
        result, cap = _stitched_output(row.input, s, plan, [p[0] for p in parts], out, command)
    except WarpfaceError as e:
        return BatchRecord(input=row.input, output=out, status="failed", windows=len(parts), error=str(e))
    return BatchRecord(input=row.input, output=out, status="tracked", frames=len(result.times),
                       seconds=round(time.perf_counter() - t0, 2), mean_mm=round(result.iterations[-1].mean_mm, 4),
                       iterations=max(_insertions(p[0].iterations) for p in parts), device=result.device,
                       node=",".join(sorted({p[2] for p in parts})), windows=len(parts))


def _stitched_output(path, settings, plan, results, out, command):
    from .pipeline import provenance_extra, write_result
    from .usd import read_capture
    result = stitch_windows(plan, results)
    ref = int(np.argmin(np.abs(plan.times - plan.reference)))
    others = np.arange(len(plan.times)) != ref
    # the header of the capture (units, axis, rates), read at the reference frame and one other only
    head_cap = read_capture(path, dataclasses.replace(settings.capture, frames=",".join(
        repr(float(t)) for t in plan.times[[ref, int(np.flatnonzero(others)[0])]]), reference_frame=plan.reference),
        scan_only=True)
    cap = dataclasses.replace(head_cap, times=plan.times, reference=ref)
    mm = cap.mm_per_unit
    e = result.error[others]
    log = IterationRecord(iteration=max(r.final_record().iteration for r in results),
                          mean_mm=float(np.nanmean(e) * mm), rmse_mm=float(np.sqrt(np.nanmean(e ** 2)) * mm),
                          keypoints=result.keypoints.count, stage="stitched windows",
                          seconds=float(sum(r.seconds for r in results)))
    result = dataclasses.replace(result, iterations=[log])
    extra = provenance_extra(path, settings)
    extra["windows"] = json.dumps([dict(frames=[float(plan.times[a]), float(plan.times[b - 1])],
                                        iterations=[x.to_dict() for x in r.iterations])
                                   for (a, b), r in zip(plan.spans, results)])
    write_result(out, result, cap, settings, command=command, extra=extra)
    return result, cap


def track_windows(capture_path: str, settings: PipelineSettings | None = None, window: int = 50,
                  overlap: int = DEFAULT_OVERLAP, *, output: str | None = None, address: str | None = None,
                  workers: int | None = None, retries: int = 2, quiet: bool = True, with_windows: bool = False,
                  command: str = "warpface.batch.track_windows"):
    """Track one long capture in overlapping frame windows that share its reference frame, one Ray task each,
    and stitch them (:func:`stitch_windows`); with ``output``, write the stitched result there too.
    Returns the stitched result: times (T,), points (T, N, 3) in the reference frame's order; with
    ``with_windows``, (stitched, WindowPlan or None, each window's own result).
    """
    s = settings or PipelineSettings()
    if output:
        from .usd.stage import check_output_path
        check_output_path(output, capture_path)       # before any work: never the input, never a bad path
    s, res = _resources(s)
    plan = plan_windows(capture_path, s, window, overlap)
    if plan is None:
        from .pipeline import track_capture, write_result
        run = track_capture(capture_path, s, report=Reporter(quiet))
        if output:
            from .pipeline import provenance_extra
            write_result(output, run.result, run.capture, s, command=command,
                         extra=provenance_extra(capture_path, s))
        return (run.result, None, [run.result]) if with_windows else run.result
    fault_dir = os.environ.get(FAULT_ENV)
    report = Reporter(quiet)
    with _ray(address, workers) as ray:
        task = ray.remote(_window_task).options(max_retries=retries, retry_exceptions=False, **res)
        refs = [task.remote(capture_path, s, spec, fault_dir, f"{os.path.basename(capture_path)}.w{w}")
                for w, spec in enumerate(plan.specs)]
        parts = [None] * len(refs)
        with report.bar(len(refs), "frame windows") as bar:
            left = list(refs)
            while left:
                done, left = ray.wait(left, num_returns=1)
                try:
                    parts[refs.index(done[0])] = ray.get(done[0])
                except Exception as e:  # noqa: BLE001
                    raise WarpfaceError(f"{capture_path}: a frame window's {_died(e)}") from None
                bar.update()
    for p in parts:
        if p[0] is None:
            raise WarpfaceError(p[1])
    results = [p[0] for p in parts]
    if output:
        stitched = _stitched_output(capture_path, s, plan, results, output, command)[0]
    else:
        stitched = stitch_windows(plan, results)
    return (stitched, plan, results) if with_windows else stitched


def _write_json(path: str, data) -> None:
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
    os.replace(tmp, path)
