"""The ``warpface`` command line. Messages go to stderr; exit codes: 0 ok, 1 failed, 2 bad usage.

The options of ``usd``, ``transfer`` and ``synth`` are generated from the settings dataclasses
(:mod:`warpface.settings`): their help, defaults, choices and groups come from the fields, so the command line
and the Python API cannot drift. ``docs/cli.md`` is this parser's help (:func:`reference`).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys
import typing

from .errors import WarpfaceError

__all__ = ["main", "reference"]

EPILOG_USD = """\
examples:
  warpface usd capture.usdc tracked.usdc
  warpface usd capture.usdc tracked.usdc --frames 0:40x2 --reference-frame 10
  warpface usd capture.usdc tracked.usda --iterations 0          # landmark-only RBF (paper section 4)
  warpface usd capture.usdc tracked.usdc --mode paper --kernel paper  # the paper's own RBF variant
  warpface usd capture.usdc tracked.usdc --report run.json --plot convergence.png
  warpface usd scanned.usdc tracked.usdc --landmarks dlib        # key points detected in the capture's images
  warpface usd capture.usdc head_tracked.usdc --template head.usda   # your own head mesh follows the face

The capture holds a PointBased scan (/Capture/scan) with time-sampled points and either a Points prim of key
points (/Capture/landmarks) or cameras with images (UsdGeomCamera + warpface:image), in which 68 landmarks are
detected and lifted onto each frame's scan; see docs/usd-contract.md. The output holds /Tracked/face (the reference
frame's points in every frame, with primvars:trackingError and an error heat map in displayColor) and
/Tracked/keypoints, with provenance in customLayerData. Lengths given in mm are converted with the capture's
metersPerUnit.
"""
HELP_WIDTH = 110   # fixed, so docs/cli.md does not depend on the terminal


class _Formatter(argparse.RawDescriptionHelpFormatter):
    def __init__(self, prog):
        super().__init__(prog, width=HELP_WIDTH, max_help_position=36)


class _Parser(argparse.ArgumentParser):
    def __init__(self, *a, **kw):
        kw.setdefault("formatter_class", _Formatter)
        super().__init__(*a, **kw)

    def error(self, message):
        self.print_usage(sys.stderr)
        print(f"warpface: usage error: {message}", file=sys.stderr)
        raise SystemExit(2)


# -- options from settings dataclasses ---------------------------------------------------------------------------

def _kind(f: dataclasses.Field, owner) -> type:
    """The argparse type of a scalar field: from its default, else its annotation."""
    if "parse" in f.metadata:
        return str
    if f.default is not None and not isinstance(f.default, str):
        return type(f.default)
    hint = typing.get_type_hints(owner).get(f.name)
    args = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
    return float if float in args else int if int in args else str


def _default_text(v) -> str:
    if isinstance(v, tuple):
        return ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v)
    return f"{v:g}" if isinstance(v, float) else str(v)


def add_settings(parser, cls, dest: str = "", group=None) -> None:
    """Add an option for every command-line field of settings class ``cls`` (and its nested settings, each an
    argument group) to ``parser``; dest prefixes the dotted destination (``track.rbf.kernel``).
    """
    target = group or parser
    for f in dataclasses.fields(cls):
        m, name = f.metadata, f"{dest}{f.name}"
        if "group" in m:
            sub = parser.add_argument_group(m["group"]) if m["group"] else target
            add_settings(parser, f.default_factory, name + ".", sub)
            continue
        if m.get("cli", True) is False:
            continue
        flag = _flag(f)
        kw = dict(dest=name, default=argparse.SUPPRESS)
        if isinstance(f.default, bool):
            kw.update(action="store_false" if f.default else "store_true", help=m["help"].replace("%", "%%"))
        else:
            default = "" if f.default is None else f" (default {_default_text(f.default)})"
            kind = _kind(f, cls)
            kw.update(type=kind, help=(m["help"] + default).replace("%", "%%"))
            if "choices" in m:
                kw["choices"] = m["choices"]
            else:
                kw["metavar"] = m.get("metavar") or {int: "N", float: "X"}.get(kind, "TEXT")
        target.add_argument(flag, **kw)


def build_settings(cls, values: dict, dest: str = ""):
    """An instance of settings class ``cls`` from parsed options ``values`` (dotted destinations); fields not
    given keep their defaults. A field with ``also`` sets those sibling fields to its value too.
    """
    kw = {}
    for f in dataclasses.fields(cls):
        name = f"{dest}{f.name}"
        if "group" in f.metadata:
            kw[f.name] = build_settings(f.default_factory, values, name + ".")
        elif name in values:
            kw[f.name] = values[name]
            for other in f.metadata.get("also", ()):
                kw[other] = values[name]
    return cls(**kw)


def _flag(f: dataclasses.Field) -> str:
    """The command-line flag of settings field f (``--no-NAME`` for a switch that is on by default)."""
    m = f.metadata
    if "flag" in m:
        return m["flag"]
    off = isinstance(f.default, bool) and f.default
    return ("--no-" if off else "--") + f.name.replace("_", "-")


def _flags(cls) -> dict:
    """{'Class.field': flag} for every command-line field of settings class cls and its nested settings: the
    validator names fields as the API knows them, and a usage error names the flag the user typed.
    """
    out = {}
    for f in dataclasses.fields(cls):
        if "group" in f.metadata:
            out.update(_flags(f.default_factory))
        elif f.metadata.get("cli", True) is not False:
            out[f"{cls.__name__}.{f.name}"] = _flag(f)
    return out


def _settings_or_usage(cls, args):
    try:
        return build_settings(cls, vars(args))
    except ValueError as e:
        message = str(e)
        for label, flag in _flags(cls).items():
            if message.startswith(label + " "):
                message = flag + message[len(label):]
                break
        raise _Usage(message) from None


class _Usage(Exception):
    """A usage error found after parsing (exit 2)."""


# -- the parser --------------------------------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="warpface", description="Track 4D face captures and transfer their motion (NVIDIA Warp + "
                                              "OpenUSD).")
    p.add_argument("--version", action="store_true", help="print the version and exit")
    sub = p.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")
    for add in (_usd_parser, _batch_parser, _transfer_parser, _synth_parser, _report_parser, _calibrate_parser, _check_parser,
                _info_parser):
        add(sub)
    return p


def _quiet(parser) -> None:
    parser.add_argument("--quiet", "-q", action="store_true", help="no progress bars or summary")


def _usd_parser(sub) -> None:
    from .settings import PipelineSettings
    u = sub.add_parser("usd", help="track a capture into a time-sampled point cache",
                       description="Track a time-sampled USD capture: the reference frame's points (or your\n"
                                   "template mesh) follow the face through every frame.", epilog=EPILOG_USD)
    u.add_argument("input", metavar="IN", help="capture (.usd, .usdc, .usda)")
    u.add_argument("output", metavar="OUT", help="tracked result; .usdc unless the name ends in .usda")
    add_settings(u, PipelineSettings)
    w = u.add_argument_group("long captures (Ray: pip install 'warpface[ray]')")
    _window_options(w)
    _quiet(u)


def _window_options(g) -> None:
    g.add_argument("--window", type=int, metavar="FRAMES", help="track in overlapping windows of FRAMES frames that "
                   "share the reference frame, one Ray task each, cross-faded over each overlap (key points are "
                   "inserted per window, so each sees less of the motion)")
    g.add_argument("--overlap", type=int, default=8, metavar="K", help="frames each window shares with the next "
                   "(default 8)")
    g.add_argument("--address", metavar="ADDR", help="join a Ray cluster: auto, or ray://HOST:10001 (default: a "
                   "local instance, started and stopped here)")
    g.add_argument("--workers", type=int, metavar="N", help="tasks at once on the local instance (default: one per "
                   "CPU; with CUDA, one per GPU)")
    g.add_argument("--retries", type=int, default=2, metavar="N", help="reruns of a task whose worker died "
                   "(default 2); a capture's own error is not retried")


EPILOG_BATCH = """\
examples:
  warpface batch shoot/*.usdc -o tracked/                       # a local Ray instance, one task per capture
  warpface batch takes.csv -o tracked/ --device cuda            # one GPU per task
  warpface batch takes.json -o tracked/ --address auto          # on the running Ray cluster
  warpface batch long_take.usdc -o tracked/ --window 50         # one take split into 50-frame windows

A manifest (.json: a list of objects; .csv: a header row) has one capture per row with the keys input
(required), output (the output's name, default the input's stem), template, frames and reference_frame; a row's
values override the options given here, which apply to every row. Paths in a manifest are relative to it.
An output that exists and whose provenance matches its row's input and options is skipped (--force redoes it), so
a stopped batch resumes where it stopped. Each row's record goes into OUTDIR/batch.json; the exit code is 1 when
any row failed.
"""


def _batch_parser(sub) -> None:
    from .settings import PipelineSettings
    b = sub.add_parser("batch", help="track many captures (or a long one in windows) on Ray",
                       description="Track captures into OUTDIR/NAME.usdc, one Ray task per capture or frame window, "
                                   "with every `warpface usd` option.", epilog=EPILOG_BATCH)
    b.add_argument("inputs", nargs="+", metavar="INPUT", help="capture files, globs, or manifests (.json, .csv)")
    b.add_argument("-o", "--outdir", required=True, metavar="OUTDIR", help="folder for the outputs and batch.json")
    b.add_argument("--force", action="store_true", help="recompute outputs that are already current")
    add_settings(b, PipelineSettings)
    _window_options(b.add_argument_group("Ray and long captures"))
    _quiet(b)


def _transfer_parser(sub) -> None:
    from .settings import TransferSettings
    x = sub.add_parser("transfer", help="transfer a tracked motion onto another face",
                       description="Transfer the motion of a tracked result (from `warpface usd`) onto a target "
                                   "face. TARGET's default prim holds a static 'face' (Mesh or Points) and "
                                   "'landmarks' (Points whose ids match the source's landmark key points).",
                       epilog="example:\n  warpface transfer tracked.usdc double.usda transferred.usdc")
    x.add_argument("source", metavar="SOURCE", help="a tracked result of `warpface usd`")
    x.add_argument("target", metavar="TARGET", help="the face to animate")
    x.add_argument("output", metavar="OUT", help="result with /Transferred/face")
    add_settings(x, TransferSettings)
    _quiet(x)


def _synth_parser(sub) -> None:
    from .settings import ScannerSettings
    y = sub.add_parser("synth", help="scan an animated mesh with a virtual multi-view rig (images, cameras, truth)",
                       description="Make a capture from an animated USD Mesh the way a multi-view scanner would: "
                                   "per-frame point clouds of the visible surface (Warp ray casting) with noise and "
                                   "outliers, a grey image from each camera, the cameras, and the ground-truth "
                                   "correspondence in OUT's stem + '.truth.npz'. Images go to OUT's stem + "
                                   "'_images/'.",
                       epilog="examples:\n  warpface synth performance.usdc capture.usdc --cameras 3 --points 100000\n"
                              "  warpface synth performance.usdc capture.usdc --write-landmarks   # also "
                              "/Capture/landmarks\n  warpface usd capture.usdc tracked.usdc"
                              "                          # detects landmarks")
    y.add_argument("input", metavar="IN", help="USD with a Mesh whose points are time-sampled")
    y.add_argument("output", metavar="OUT", help="capture to write (.usdc, .usd or .usda)")
    y.add_argument("--mesh-prim", metavar="PATH", help="the animated mesh (default: the only one)")
    y.add_argument("--frames", metavar="FRAMESPEC", help="time codes to scan (default: all)")
    y.add_argument("--write-landmarks", action="store_true", help="also write /Capture/landmarks from the mesh's "
                   "warpface:landmarkVertices (the true positions, for comparison)")
    add_settings(y, ScannerSettings)
    y.add_argument("--device", default=None, help="cpu, cuda or cuda:N")
    _quiet(y)


def _report_parser(sub) -> None:
    r = sub.add_parser("report", help="an HTML report of a tracked result: convergence, per-frame error, heat maps",
                       description="Write one HTML page with PNGs beside it (in REPORT-stem_files/): what the run "
                                   "chose for the capture (its notes), the convergence curve, per-frame error "
                                   "statistics, error heat-map renders of chosen frames (ray "
                                   "cast with Warp) and the key points over the reference face. A result tracked "
                                   "with --template also gets its placement: how much the wrap stretched or "
                                   "squeezed the template's skin, and where the template's landmarks landed "
                                   "against the capture's.",
                       epilog="example:\n  warpface report tracked.usdc -o report.html --frames 0,12,24")
    r.add_argument("input", metavar="TRACKED", help="a result of `warpface usd`")
    r.add_argument("-o", "--output", required=True, metavar="REPORT.html")
    r.add_argument("--frames", metavar="FRAMESPEC", help="time codes to render (default: reference, median and worst)")
    r.add_argument("--size", type=int, default=640, help="render size in pixels (default 640)")
    r.add_argument("--heatmap-max-mm", type=float, default=2.0, help="error at the red end (default 2)")
    r.add_argument("--face-forward", default="0,0,1", metavar="X,Y,Z", help="the direction the face looks "
                   "(default 0,0,1)")
    r.add_argument("--template", metavar="HEAD.usd", help="the template the result was tracked with (default: the "
                   "one its provenance names; the placement section is left out when that file is gone)")
    r.add_argument("--device", default=None, help="cpu, cuda or cuda:N")
    _quiet(r)


def _calibrate_parser(sub) -> None:
    from .settings import LIFT_COMBINE
    k = sub.add_parser("calibrate", help="fit per-landmark offsets from a detector's landmarks to the ones you want",
                       description="Detect landmarks in a capture's images and fit the per-landmark offsets (in a "
                                   "face-aligned frame) that carry them onto the capture's own key points, which "
                                   "must be the 68 iBUG landmarks as you define them (ids 0-67). Use a capture of "
                                   "your template or rig with known landmarks, e.g. from `warpface synth "
                                   "--write-landmarks`; pass the result to `warpface usd --landmark-calibration`.",
                       epilog="example:\n  warpface synth head_rom.usdc calib_capture.usdc --write-landmarks\n"
                              "  warpface calibrate calib_capture.usdc dlib_to_head.json --landmarks dlib\n"
                              "  warpface usd shoot.usdc tracked.usdc --landmark-calibration dlib_to_head.json")
    k.add_argument("input", metavar="CAPTURE", help="a capture with cameras, images and its wanted landmarks")
    k.add_argument("output", metavar="OUT.json")
    k.add_argument("--landmarks", metavar="BACKEND", help="dlib, mediapipe, opencv-lbf:PATH or several joined by + "
                   "(default: first installed)")
    k.add_argument("--lift", choices=LIFT_COMBINE, default="triangulate", help="how views combine (default "
                   "triangulate)")
    k.add_argument("--frames", metavar="FRAMESPEC", help="time codes to use (default: all)")
    k.add_argument("--device", default=None, help="cpu, cuda or cuda:N")
    _quiet(k)


def _check_parser(sub) -> None:
    c = sub.add_parser("check", help="validate a file: UsdValidation plus the output-contract checks",
                       description="Run UsdValidation and the geometry checks of the warpface output contract.")
    c.add_argument("file", metavar="FILE")
    c.add_argument("--capture", action="store_true", help="only UsdValidation (for captures, not tracked results)")


def _info_parser(sub) -> None:
    n = sub.add_parser("info", help="summarise what a USD file holds",
                       description="Summarise what a USD file holds: units, time codes, the default prim, every point "
                                   "set and camera; for a tracked result also the command that made it and what the "
                                   "run chose for the capture (its notes).")
    n.add_argument("file", metavar="FILE")


def reference() -> str:
    """The command-line reference (docs/cli.md): every command's help, as the parser prints it."""
    p = _parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    out = ["# Command-line reference", "", "Generated from the parser (`python -m warpface.cli --markdown`); "
           "`tests/test_cli.py` fails when it is stale.", "", "```", p.format_help().rstrip(), "```"]
    for name, sp in sub.choices.items():
        out += ["", f"## warpface {name}", "", "```", sp.format_help().rstrip(), "```"]
    return "\n".join(out) + "\n"


# -- the commands ------------------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code."""
    argv = sys.argv[1:] if argv is None else argv
    parser = _parser()
    args = parser.parse_args(argv)
    if args.version:
        from . import __version__
        print(__version__)
        return 0
    if not args.command:
        parser.print_help(sys.stderr)
        return 2
    commands = {"usd": _cmd_usd, "batch": _cmd_batch, "check": _cmd_check, "info": _cmd_info, "transfer": _cmd_transfer,
                "synth": _cmd_synth, "report": _cmd_report, "calibrate": _cmd_calibrate}
    try:
        return commands[args.command](args, "warpface " + " ".join(shlex.quote(a) for a in argv))
    except _Usage as e:
        print(f"warpface: usage error: {e}", file=sys.stderr)
        return 2
    except WarpfaceError as e:
        print(f"warpface: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("warpface: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - a pipeline tool reports, it does not dump tracebacks
        if os.environ.get("WARPFACE_DEBUG"):
            raise
        print(f"warpface: internal error: {type(e).__name__}: {e} (set WARPFACE_DEBUG=1 for a traceback)",
              file=sys.stderr)
        return 1


def _cmd_usd(args, command: str) -> int:
    from .pipeline import track_file
    from .settings import PipelineSettings
    settings = _settings_or_usage(PipelineSettings, args)
    if args.window is not None:
        from .batch import track_windows
        _check_ray_args(args)
        r = track_windows(args.input, settings, args.window, args.overlap, output=args.output, address=args.address,
                          workers=args.workers, retries=args.retries, quiet=args.quiet, command=command)
        if not args.quiet:
            print(f"warpface: {len(r.times)} frames, {r.points.shape[1]} points, {r.notes[-1]}, error mean "
                  f"{r.iterations[-1].mean_mm:.3f} mm -> {args.output}", file=sys.stderr)
        return 0
    run = track_file(args.input, args.output, settings, quiet=args.quiet, command=command)
    if not args.quiet:
        s = run.summary(args.input, args.output)
        print(f"warpface: {s['frames']} frames, {s['points']} points, {s['keypoints']} key points "
              f"({s['added']} added), error mean {s['mean_mm']:.3f} mm rmse {s['rmse_mm']:.3f} mm, "
              f"{s['seconds']:.1f} s on {s['device']} -> {args.output}", file=sys.stderr)
    return 0


def _check_ray_args(args) -> None:
    if args.window is not None and args.window < 2:
        raise _Usage("--window must be at least 2 frames")
    if args.window is not None and not 0 <= args.overlap < args.window:
        raise _Usage("--overlap must be at least 0 and below --window")
    if args.workers is not None and args.workers < 1:
        raise _Usage("--workers must be at least 1")
    if args.retries < 0:
        raise _Usage("--retries must be at least 0")


def _cmd_batch(args, command: str) -> int:
    from .batch import read_rows, track_many
    from .settings import PipelineSettings
    settings = _settings_or_usage(PipelineSettings, args)
    if settings.output.report or settings.output.plot:
        raise _Usage("--report and --plot name one file; a batch writes OUTDIR/batch.json instead")
    _check_ray_args(args)
    rows = read_rows(args.inputs)
    records = track_many(rows, settings, args.outdir, address=args.address, workers=args.workers,
                         retries=args.retries, force=args.force, window=args.window, overlap=args.overlap,
                         quiet=args.quiet, command=command)
    if not args.quiet:
        print(_record_table(records), file=sys.stderr)
    failed = sum(r.status == "failed" for r in records)
    print(f"warpface: {len(records) - failed} of {len(records)} captures ok"
          + (f", {failed} failed" if failed else "") + f" -> {os.path.join(args.outdir, 'batch.json')}",
          file=sys.stderr)
    return 1 if failed else 0


def _record_table(records) -> str:
    cols = ("capture", "status", "frames", "seconds", "mean mm", "iterations", "device", "node")
    rows = [(os.path.basename(r.output), r.status, r.frames, r.seconds, r.mean_mm, r.iterations, r.device, r.node)
            for r in records]
    rows = [["" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v)) for v in row] for row in rows]
    width = [max(len(c), *(len(row[k]) for row in rows)) for k, c in enumerate(cols)]
    line = lambda vals: "  ".join(v.ljust(w) for v, w in zip(vals, width))  # noqa: E731
    out = [line(cols), line(["-" * w for w in width])] + [line(row) for row in rows]
    out += [f"{os.path.basename(r.output)}: {r.error}" for r in records if r.error]
    return "\n".join(out)


def _xyz(text: str) -> tuple:
    from .settings import parse_xyz
    try:
        return parse_xyz(text)
    except ValueError as e:
        raise _Usage(str(e)) from None


def _cmd_check(args, command: str) -> int:
    from .usd import check_file
    problems = check_file(args.file, tracked=not args.capture)
    for p in problems:
        print(f"{args.file}: {p}", file=sys.stderr)
    if problems:
        print(f"warpface: check failed: {len(problems)} problem(s) in {args.file}", file=sys.stderr)
        return 1
    print(f"{args.file}: ok", file=sys.stderr)
    return 0


def _cmd_transfer(args, command: str) -> int:
    import time

    from . import transfer_file
    from .settings import TransferSettings
    s = _settings_or_usage(TransferSettings, args)
    t0 = time.perf_counter()
    times, pts = transfer_file(args.source, args.target, args.output, s, quiet=args.quiet, command=command)
    if not args.quiet:
        print(f"warpface: {len(times)} frames, {pts.shape[1]} target points, method {s.method}, "
              f"{time.perf_counter() - t0:.1f} s -> {args.output}", file=sys.stderr)
    return 0


def _cmd_synth(args, command: str) -> int:
    import numpy as np

    from . import __version__
    from .device import resolve_device
    from .geometry import Topology
    from .settings import ScannerSettings, settings_json
    from .synth import synthesize
    from .usd.stage import check_output_path
    from .usd.synthetic import read_animated_mesh, write_synthetic
    st = _settings_or_usage(ScannerSettings, args)
    check_output_path(args.output, args.input)
    m = read_animated_mesh(args.input, mesh_prim=args.mesh_prim, frames=args.frames)
    if args.write_landmarks and m["landmark_vertices"] is None:
        raise WarpfaceError(f"{args.input}: --write-landmarks needs warpface:landmarkVertices (int[]) on {m['prim']}")
    tris = Topology(m["counts"], m["indices"]).triangles()
    syn = synthesize(m["vertices"], tris, m["times"], settings=st, mm_per_unit=m["meters_per_unit"] * 1000.0,
                     device=resolve_device(args.device), landmark_vertices=m["landmark_vertices"], quiet=args.quiet)
    prov = {"version": __version__, "command": command, "input": os.path.abspath(args.input),
            "scanner": settings_json(st)}
    extra = write_synthetic(args.output, syn, triangles=tris, vertices=m["vertices"],
                            meters_per_unit=m["meters_per_unit"], up_axis=m["up_axis"], fps=m["fps"], tcps=m["tcps"],
                            provenance=prov, write_landmarks=args.write_landmarks,
                            landmark_vertices=m["landmark_vertices"])
    if not args.quiet:
        n = int(np.mean([len(s) for s in syn.scans]))
        print(f"warpface: {len(syn.times)} frames, {len(syn.cameras)} cameras, ~{n} points per frame -> "
              f"{args.output} (images in {extra['images']}, truth in {extra['truth']})", file=sys.stderr)
    return 0


def _cmd_report(args, command: str) -> int:
    import numpy as np

    from .device import resolve_device
    from .frames import select_times
    from .report import write_report
    from .usd import read_target, read_tracked
    fwd = _xyz(args.face_forward)
    if args.size < 32:
        raise _Usage("--size must be at least 32")
    if not args.output.lower().endswith((".html", ".htm")):
        raise _Usage("-o must name an .html file")
    if os.path.abspath(args.output) == os.path.abspath(args.input):
        raise WarpfaceError(f"{args.output}: is the input file; refusing to overwrite it")
    tr = read_tracked(args.input)
    template = None
    path = args.template or tr.provenance.get("template")
    if path and (args.template or os.path.isfile(path)):
        template = read_target(path).in_units(tr.meters_per_unit)
    elif path and not args.quiet:
        print(f"warpface: {path}: the template the result names is gone; no placement section "
              f"(--template names it)", file=sys.stderr)
    frames = None
    if args.frames:
        try:
            frames = np.asarray(select_times(tr.times, args.frames))
        except ValueError as e:
            raise _Usage(f"--frames: {e}") from None
        if len(frames) == 0:
            raise WarpfaceError(f"{args.input}: --frames {args.frames} selects none of its time codes")
    out = write_report(tr, args.output, frames=frames, size=args.size, heatmap_max_mm=args.heatmap_max_mm,
                       forward=fwd, device=resolve_device(args.device), source=os.path.abspath(args.input),
                       template=template)
    if not args.quiet:
        print(f"warpface: report with {len(out['images'])} images -> {args.output}", file=sys.stderr)
    return 0


def _cmd_calibrate(args, command: str) -> int:
    from . import __version__
    from .calibration import calibrate_capture
    if not args.output.lower().endswith(".json"):
        raise _Usage("OUT must be a .json file")
    if os.path.abspath(args.output) == os.path.abspath(args.input):
        raise WarpfaceError(f"{args.output}: is the input file; refusing to overwrite it")
    frames, before = calibrate_capture(args.input, args.output, backend=args.landmarks, combine=args.lift,
                                       frames=args.frames, device=args.device, quiet=args.quiet, version=__version__)
    if not args.quiet:
        print(f"warpface: {frames} frames; detected landmarks were {before:.2f} mm (median, inner 51) from the "
              f"wanted ones -> {args.output}", file=sys.stderr)
    return 0


def run() -> None:
    """The ``warpface`` command: :func:`main`, then the process ends at once with its exit code.

    Every output is complete by then (written to a temporary file and renamed into place), so the interpreter's own
    teardown, which unloads Warp's modules and releases the CUDA context object by object, is skipped: the
    operating system and the driver free the process's memory and device as it ends.
    """
    try:
        code = main()
    except SystemExit as e:          # argparse's usage errors (2) and --help (0)
        if e.code is None or isinstance(e.code, int):
            code = e.code or 0
        else:                        # sys.exit("message"): the interpreter's own convention
            print(e.code, file=sys.stderr)
            code = 1
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):    # a reader that closed the pipe early
            pass
    os._exit(code)


def _cmd_info(args, command: str) -> int:
    from .usd import describe_capture
    print(describe_capture(args.file))
    return 0


if __name__ == "__main__":
    if sys.argv[1:] == ["--markdown"]:
        sys.stdout.write(reference())
    else:
        run()
