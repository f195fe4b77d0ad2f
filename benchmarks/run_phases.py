"""Where a whole `warpface usd` process spends its wall time, from its launch to the shell seeing it end.

    python benchmarks/run_phases.py [CAPTURE.usdc] [--points 150000] [--frames 40] [--device cuda:0] [--runs 4]
                                    [--teardown]

Each run is a fresh interpreter that does what the command does (imports the CLI, starts Warp on the device,
`warpface.track_file` with the CLI's default settings, then ends as `warpface.cli.run` ends it, or with the
interpreter's own teardown with --teardown) and prints a timestamp after each phase; this process times its launch
and its end. Columns, seconds: the interpreter's start, importing the CLI, Warp's start on the device, reading,
the rest of `track_file` besides reading, tracking and writing (OpenUSD's import, the tracker's setup: the scans'
index), tracking, writing, the process's end, and the wall time. The first run compiles the kernels on a machine's
first use.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
from _common import sample_arguments, sample_capture, table  # noqa: E402

CHILD = r"""
import time
T0 = time.time()
import json, os, sys
import warpface.cli
T1 = time.time()
import warp as wp
wp.init()
wp.get_device(sys.argv[3])
T2 = time.time()
import warpface
from warpface.cli import _parser, build_settings
from warpface.settings import PipelineSettings
args = _parser().parse_args(["usd", sys.argv[1], sys.argv[2], "--device", sys.argv[3], "-q"])
run = warpface.track_file(sys.argv[1], sys.argv[2], build_settings(PipelineSettings, vars(args)), quiet=True)
T3 = time.time()
print(json.dumps(dict(t0=T0, imports=T1 - T0, warp=T2 - T1, track_file=T3 - T2, read=run.read_seconds,
                      track=run.track_seconds, write=run.write_seconds, last=time.time())), flush=True)
if sys.argv[4] == "fast":
    sys.stderr.flush()
    os._exit(0)
"""


def one_run(capture: str, out: str, device: str, teardown: bool) -> dict:
    """The phases of one fresh process tracking ``capture`` into ``out`` (seconds)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")]))
    launch = time.time()
    p = subprocess.run([sys.executable, "-c", CHILD, capture, out, device, "teardown" if teardown else "fast"],
                       capture_output=True, text=True, env=env)
    end = time.time()
    if p.returncode != 0:
        raise SystemExit(f"run_phases: the run failed: {p.stderr.strip().splitlines()[-1:]}")
    d = json.loads(p.stdout.strip().splitlines()[-1])
    rest = d["track_file"] - d["read"] - d["track"] - d["write"]
    return dict(start=d["t0"] - launch, imports=d["imports"], warp=d["warp"], read=d["read"], setup=rest,
                track=d["track"], write=d["write"], end=end - d["last"], wall=end - launch)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sample_arguments(ap)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--teardown", action="store_true",
                    help="end each run with the interpreter's teardown instead of as the command ends it")
    a = ap.parse_args()
    capture = sample_capture(a.capture, a.points, a.frames)
    out = os.path.join(tempfile.gettempdir(), f"warpface-phases-{os.getpid()}.usdc")
    cols = ["run", "start", "imports", "warp", "read", "setup", "track", "write", "end", "wall"]
    rows = []
    try:
        for i in range(a.runs):
            r = one_run(capture, out, a.device, a.teardown)
            rows.append({"run": i + 1, **{k: f"{v:.3f}" for k, v in r.items()}})
    finally:
        if os.path.exists(out):
            os.remove(out)
    print(f"{capture} on {a.device}, the process ending {'with teardown' if a.teardown else 'as warpface.cli.run does'}")
    table(rows, cols)


if __name__ == "__main__":
    main()
