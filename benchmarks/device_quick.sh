#!/usr/bin/env bash
# A short GPU run for a tight device budget: the CUDA half of the test suite and the RBF/nearest benchmarks.
set -uo pipefail
ln -sfn ../kernels warpface/kernels
export PYTHONPATH="$PWD:${PYTHONPATH:-}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
(time python3 -m pytest -q tests -k "cuda" -p no:cacheprovider) > "$OUT/pytest_cuda.txt" 2>&1
python3 benchmarks/bench_rbf.py --cpu-frames 1 > "$OUT/bench_rbf.txt" 2>&1
python3 benchmarks/bench_nearest.py --cpu-frames 1 > "$OUT/bench_nearest.txt" 2>&1
tail -n 4 "$OUT"/*.txt
