#!/usr/bin/env bash
# Run on the GPU machine (see benchmarks/RESULTS.md): the test suite on CUDA, then the benchmarks.
# Expects warp-lang/usd-core and friends on PYTHONPATH (carried wheels; pycpd from .whl when carried);
# imports warpface from the tree. Each step has its own time limit so that one slow step cannot eat the call.
set -uo pipefail
ln -sfn ../kernels warpface/kernels          # the source tree's stand-in for setuptools' package-dir mapping
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1
if ls .whl/*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
fi
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  python3 -c "import warp as wp; wp.init(); print(wp.get_cuda_device(0).name)"; } > "$OUT/gpu.txt" 2>&1
(time timeout ${T_TESTS:-360} python3 -m pytest -q tests -p no:cacheprovider) > "$OUT/pytest_cuda.txt" 2>&1
{ timeout 90 python3 benchmarks/bench_rbf.py --cpu-frames 1
  timeout 90 python3 benchmarks/bench_nearest.py --cpu-frames 1
  timeout 90 python3 benchmarks/bench_gmm.py; } > "$OUT/bench_kernels.txt" 2>&1
timeout ${T_PIPE:-200} python3 benchmarks/bench_pipeline.py --devices cuda:0 ${PIPE_ARGS:-} > "$OUT/bench_pipeline.txt" 2>&1
tail -n 25 "$OUT"/*.txt
