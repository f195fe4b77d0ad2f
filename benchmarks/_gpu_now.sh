set -uo pipefail
ln -sfn ../kernels warpface/kernels; ln -sfn ../kernels .ref/warpface/kernels
export PYTHONPATH=$PWD:$PYTHONPATH PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > $OUT/gpu.txt 2>&1
lscpu | grep "Model name" >> $OUT/gpu.txt
timeout 150 python3 -m pytest -q -p no:cacheprovider tests/test_nearest.py -k cuda > $OUT/pytest.txt 2>&1
timeout 150 python3 benchmarks/_span_sweep.py cuda:0 40 0.5 1.0 1.5 2.0 3.0 > $OUT/span.txt 2>&1
PYTHONPATH=$PWD/.ref:${PYTHONPATH#$PWD:} timeout 100 python3 benchmarks/_span_sweep.py cuda:0 40 0.5 > $OUT/span_ref.txt 2>&1
timeout 60 python3 benchmarks/bench_nearest.py --devices cuda:0 > $OUT/bench_nearest.txt 2>&1
python3 -X importtime -c "import warpface.cli" 2> $OUT/importtime.txt
STEP=compare REF_TREE=.ref bash benchmarks/device_run.sh > /dev/null 2>&1
tail -n 30 $OUT/*.txt | grep -v "import time"
