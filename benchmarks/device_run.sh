#!/usr/bin/env bash
# Run on the GPU machine (see benchmarks/RESULTS.md): STEP=tests runs the test suite on CUDA, STEP=bench the stage
# benchmark (bench_stages.py: kernels against scipy/cKDTree/pycpd on CPU and CUDA, whole runs at three sizes on CUDA,
# streaming and peak memory), STEP=profile the whole 150k x 40 run's profile (profile_run.py: stages, functions,
# kernels; once more with blocking launches), STEP=compare the 150k x 40 sample tracked by this tree and by the
# reference tree REF_TREE (a `git archive REV warpface kernels` extracted in a carried folder), each twice, with
# the wall times and benchmarks/compare_usd.py's verdict (RUNS=N runs of each, default 2; TEXTURE=1 the sample
# with its skin pattern as the points' colours, then bench_flow_reads.py and that run's profile); STEP=essentials, for a short lease, the CUDA tests of the
# RBF, nearest-point and registration modules, then compare, then the RBF and nearest-point stage rows alone (about
# 4 minutes); STEP=start the process start and RUNS whole `warpface usd` runs (default 4) of the 150k x 40 sample
# with the bytecode compiled first, as an installed package has it (pip compiles at install; the carried tree and
# wheels arrive without), then `python -X importtime` of the CLI; STEP=phases the same sample's whole runs (RUNS,
# default 4) split into their phases by benchmarks/run_phases.py, ending as the command does and with the
# interpreter's teardown; STEP=rbf the CUDA tests of the RBF module, then bench_rbf.py with its sweep of the block GEMM's shapes.
# PYTEST_ARGS narrows the tests (e.g. "-k cuda"). Expects warp-lang/usd-core and friends on PYTHONPATH (carried
# wheels; pycpd and trimesh, which the tests need, from .whl when carried); imports warpface from the tree. Each
# step has its own time limit.
set -uo pipefail
ln -sfn ../kernels warpface/kernels          # the source tree's stand-in for setuptools' package-dir mapping
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1
if ls .whl/*.whl >/dev/null 2>&1 && [ ! -d /tmp/site/pycpd ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
fi
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  python3 -c "import warp as wp; wp.init(); print(wp.get_cuda_device(0).name, wp.__version__)"; } > "$OUT/gpu.txt" 2>&1
case "${STEP:-all}" in
  tests|all)
    (time timeout ${T_TESTS:-420} python3 -m pytest -q tests -p no:cacheprovider ${PYTEST_ARGS:-}) > "$OUT/pytest_cuda.txt" 2>&1 ;;
esac
case "${STEP:-all}" in
  bench|all)
    timeout ${T_BENCH:-540} python3 benchmarks/bench_stages.py --devices cpu cuda:0 --whole-devices cuda:0 \
      --frames-per-chunk 10 ${BENCH_ARGS:-} 2>&1 | tee "$OUT/bench_stages.txt" >/dev/null ;;
esac
case "${STEP:-all}" in
  profile|all)
    timeout ${T_PROFILE:-240} python3 benchmarks/profile_run.py --device cuda:0 --kernels --top 40 \
      > "$OUT/profile_cuda.txt" 2>&1
    CUDA_LAUNCH_BLOCKING=1 timeout ${T_PROFILE:-240} python3 benchmarks/profile_run.py --device cuda:0 --top 50 \
      > "$OUT/profile_cuda_blocking.txt" 2>&1 ;;
esac
case "${STEP:-all}" in
  essentials)
    (time timeout 90 python3 -m pytest -q -x -p no:cacheprovider tests/test_rbf.py tests/test_nearest.py \
        tests/test_registration.py -k cuda) > "$OUT/pytest_cuda.txt" 2>&1
    STEP=compare bash "$0"
    timeout 60 python3 benchmarks/bench_rbf.py --devices cuda:0 --centres 500 > "$OUT/bench_rbf.txt" 2>&1
    timeout 60 python3 benchmarks/bench_nearest.py --devices cuda:0 > "$OUT/bench_nearest.txt" 2>&1 ;;
esac
case "${STEP:-all}" in
  rbf)
    (time timeout 120 python3 -m pytest -q -p no:cacheprovider tests/test_rbf.py -k cuda) > "$OUT/pytest_rbf.txt" 2>&1
    timeout ${T_RBF:-240} python3 benchmarks/bench_rbf.py --devices cuda:0 --centres 68 200 500 --sweep \
      > "$OUT/bench_rbf.txt" 2>&1 ;;
esac
case "${STEP:-all}" in
  compare)
    S=/tmp/warpface-profile-150000x40${TEXTURE:+-textured}.usdc
    [ -f "$S" ] || python3 usd_samples/make_sample.py "$S" --points 150000 --frames 40 ${TEXTURE:+--texture} > /dev/null
    ref=$(realpath "$REF_TREE") && ln -sfn ../kernels "$ref/warpface/kernels"
    for i in $(seq "${RUNS:-2}"); do     # the first run of each compiles its kernels: the later ones are the figures
      ( cd /tmp && PYTHONPATH="$ref:${PYTHONPATH#"$PWD:"}" /usr/bin/time -f "reference %e s" \
          timeout 120 python3 -m warpface.cli usd "$S" /tmp/reference.usdc --device cuda:0 -q ) >> "$OUT/compare.txt" 2>&1
      /usr/bin/time -f "this tree %e s" timeout 120 python3 -m warpface.cli usd "$S" /tmp/this.usdc --device cuda:0 -q \
          >> "$OUT/compare.txt" 2>&1
    done
    python3 benchmarks/compare_usd.py /tmp/reference.usdc /tmp/this.usdc >> "$OUT/compare.txt" 2>&1
    if [ -n "${TEXTURE:-}" ]; then     # the colour flow's reads on each grid level, then the run's profile
      timeout 90 python3 benchmarks/bench_flow_reads.py "$S" --device cuda:0 > "$OUT/flow_reads.txt" 2>&1
      timeout ${T_PROFILE:-240} python3 benchmarks/profile_run.py "$S" --device cuda:0 --kernels --top 30 \
        > "$OUT/profile_textured.txt" 2>&1
    fi ;;
esac
case "${STEP:-all}" in
  phases)
    python3 -m compileall -q -j 0 warpface kernels $(echo "${PYTHONPATH}" | tr ':' ' ') > /dev/null 2>&1
    python3 benchmarks/run_phases.py --device cuda:0 --runs "${RUNS:-4}" > "$OUT/phases.txt" 2>&1
    python3 benchmarks/run_phases.py --device cuda:0 --runs "${RUNS:-4}" --teardown >> "$OUT/phases.txt" 2>&1 ;;
esac
case "${STEP:-all}" in
  start)
    python3 -m compileall -q -j 0 warpface kernels $(echo "${PYTHONPATH}" | tr ':' ' ') > /dev/null 2>&1
    S=/tmp/warpface-profile-150000x40.usdc
    [ -f "$S" ] || python3 usd_samples/make_sample.py "$S" --points 150000 --frames 40 > /dev/null
    for i in $(seq "${RUNS:-4}"); do     # the first whole run compiles the kernels: the later ones are the figures
      /usr/bin/time -f "start %e s" python3 -c "import warpface.cli, warp as wp; wp.init(); wp.get_device('cuda:0')" \
        >> "$OUT/start.txt" 2>&1
      /usr/bin/time -f "whole run %e s" timeout 120 python3 -m warpface.cli usd "$S" /tmp/this.usdc --device cuda:0 -q \
        >> "$OUT/start.txt" 2>&1
    done
    python3 -X importtime -c "import warpface.cli" 2> "$OUT/importtime.txt" ;;
esac
tail -n 40 "$OUT"/*.txt
