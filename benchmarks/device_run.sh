#!/usr/bin/env bash
# Run on the GPU machine (see benchmarks/RESULTS.md): the test suite on CUDA, then the benchmarks.
# Expects warp-lang/usd-core and friends on PYTHONPATH (carried wheels); imports warpface from the tree.
set -uo pipefail
ln -sfn ../kernels warpface/kernels          # the source tree's stand-in for setuptools' package-dir mapping
export PYTHONPATH="$PWD:${PYTHONPATH:-}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
python3 -c "import warp as wp; wp.init(); print(wp.get_cuda_device(0).name)" >> "$OUT/gpu.txt" 2>&1
(time python3 -m pytest -q tests -p no:cacheprovider) > "$OUT/pytest_cuda.txt" 2>&1
python3 benchmarks/bench_rbf.py --cpu-frames 1 > "$OUT/bench_rbf.txt" 2>&1
python3 benchmarks/bench_nearest.py --cpu-frames 1 > "$OUT/bench_nearest.txt" 2>&1
python3 benchmarks/bench_pipeline.py --devices cuda:0 > "$OUT/bench_pipeline.txt" 2>&1
tail -n 3 "$OUT"/*.txt
