"""Where a whole tracking run spends its time: the method's stages, the Python functions and the device kernels.

    python benchmarks/profile_run.py [CAPTURE.usdc] [--points 150000] [--frames 40] [--device cuda:0]
                                     [--kernels] [--top 35] [--stats OUT.prof]

CAPTURE defaults to the procedural sample at --points x --frames (usd_samples/make_sample.py, made once in the
temp folder). Prints the run's stage table (read, index, head motion and deformation choice, each insertion
iteration's candidates / refine / evaluate, surface projection, write), then cProfile's functions by total and
cumulative time. On CUDA, kernel launches are asynchronous: time lands where the host next waits, so run it once
more with ``CUDA_LAUNCH_BLOCKING=1`` to put each kernel's time under the function that launched it. --kernels
adds Warp's activity timing: every kernel and copy, summed by name (count, total ms).
"""
import argparse
import cProfile
import io
import os
import pstats
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)
from _common import sample_arguments, sample_capture  # noqa: E402


def _kernel_table(results, top: int) -> None:
    agg: dict = {}
    for r in results:
        name = r.name.split("(")[0][:60]
        n, ms = agg.get(name, (0, 0.0))
        agg[name] = (n + 1, ms + r.elapsed)
    total = sum(ms for _, ms in agg.values())
    print(f"\ndevice activity: {total:.1f} ms in {sum(n for n, _ in agg.values())} launches and copies")
    print(f"{'kernel or copy':60s} {'count':>7s} {'ms':>9s} {'share':>6s}")
    for name, (n, ms) in sorted(agg.items(), key=lambda kv: -kv[1][1])[:top]:
        print(f"{name:60s} {n:7d} {ms:9.1f} {ms / max(total, 1e-9):6.1%}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sample_arguments(ap)
    ap.add_argument("--iterations", type=int, default=None, help="section 5 iterations (default: the settings')")
    ap.add_argument("--kernels", action="store_true", help="Warp activity timing of every kernel and copy (CUDA)")
    ap.add_argument("--top", type=int, default=35)
    ap.add_argument("--stats", help="also save cProfile's statistics here (read with pstats or snakeviz)")
    a = ap.parse_args()

    import dataclasses

    import warp as wp

    from warpface.pipeline import track_capture, write_result
    from warpface.progress import Reporter
    from warpface.settings import PipelineSettings, TrackSettings
    wp.config.quiet = True
    wp.init()
    cap = sample_capture(a.capture, a.points, a.frames)
    track = TrackSettings(device=a.device)
    if a.iterations is not None:
        track = dataclasses.replace(track, insertion=dataclasses.replace(track.insertion, iterations=a.iterations))
    s = PipelineSettings(track=track)
    out = os.path.join(tempfile.mkdtemp(), "out.usdc")
    if a.kernels:
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    run = track_capture(cap, s, report=Reporter(True))
    t1 = time.perf_counter()
    write_result(out, run.result, run.capture, s, command="profile_run")
    prof.disable()
    t2 = time.perf_counter()
    kernels = wp.timing_end() if a.kernels else None
    r = run.result
    print(f"{cap}: {r.points.shape[1]} points x {len(r.times)} frames on {r.device}; "
          f"CUDA_LAUNCH_BLOCKING={os.environ.get('CUDA_LAUNCH_BLOCKING', '0')}")
    print(f"read {run.read_seconds:.2f} s, track {run.track_seconds:.2f} s, write {t2 - t1:.2f} s, "
          f"whole {t2 - t0:.2f} s; final mean {r.final_record().mean_mm:.4f} mm\n")
    print(f"{'iteration':>9s} {'s':>7s} {'candidates':>10s} {'refine':>7s} {'evaluate':>8s} {'key points':>10s}")
    for row in r.iterations:
        st = row.stage_seconds or {}
        print(f"{row.iteration:9d} {row.seconds:7.2f} {st.get('candidates', 0):10.3f} {st.get('refine', 0):7.3f} "
              f"{st.get('evaluate', 0):8.3f} {row.keypoints:10d}")
    for sort in ("tottime", "cumulative"):
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats(sort).print_stats(a.top)
        text = buf.getvalue()
        print(f"\n--- functions by {sort} ---")
        print(text[text.find("ncalls"):].rstrip())
    if a.stats:
        prof.dump_stats(a.stats)
    if kernels is not None:
        _kernel_table(kernels, a.top)


if __name__ == "__main__":
    main()
