#!/usr/bin/env bash
# Runs on the GPU machine (see README "Performance"): the test suite with CUDA enabled, then the
# kernel benchmarks on the same card, one after the other. Output: JSON lines and logs under $OUT
# (or ./out). Usage: bash benchmarks/gpu_suite.sh [tests|bench|all|profile|demo]
# tests: PYTEST_ARGS (e.g. "-k cuda") narrows the run and PYTEST_LOG names its log (default pytest_cuda.log);
# demo: configs/demo.yaml with --device cuda (its own scene, generated there), metrics.json -> demo_cuda_metrics.json
set -u
what=${1:-all}
out=${OUT:-out}
mkdir -p "$out"
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/warpcache} PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/gpu.txt"
if [ "$what" = tests ] || [ "$what" = all ]; then
  timeout ${TEST_TIMEOUT:-330} python3 -m pytest -q -p no:cacheprovider -x --durations=15 tests ${PYTEST_ARGS:-} 2>&1 | tee "$out/${PYTEST_LOG:-pytest_cuda.log}" | tail -40
fi
if [ "$what" = bench ] || [ "$what" = all ]; then
  b="$out/bench_cuda.jsonl"
  run() { echo "## $*" >&2; timeout ${BENCH_TIMEOUT:-150} python3 "$@" 2>>"$out/bench_cuda.err" | tee -a "$b"; }
  run benchmarks/bench_raster.py --device cuda --size large
  # the grid's triangulation: tetgen when installed (optional extra), else scipy (~85 s for 1M points on the
  # H200 host, cached in /tmp for later calls); MT_BACKEND=tetgen to insist
  run benchmarks/bench_marching_tets.py --device cuda --points 1000000 --backend "${MT_BACKEND:-auto}" --breakdown --overhead
  run benchmarks/bench_marching_tets.py --device cuda --points 250000 --backend "${MT_BACKEND:-auto}" --breakdown
  run benchmarks/bench_offset.py --device cuda --size large
  run benchmarks/bench_hashgrid.py --device cuda --backend both --size both
  [ -n "${SWEEP:-}" ] && run benchmarks/bench_hashgrid.py --device cuda --backend warp --size large --sweep --no-mem --count
  run benchmarks/bench_neus.py --device cuda --size large
  [ -f benchmarks/bench_delaunay.py ] && run benchmarks/bench_delaunay.py --device cuda --size large
  tail -20 "$out/bench_cuda.err"
fi
if [ "$what" = profile ]; then
  # per-kernel device time of the kernel benchmarks' steps (torch.profiler), text tables
  p="$out/profile_kernels.txt"
  prof() { echo "## $*" | tee -a "$p"; timeout ${BENCH_TIMEOUT:-150} python3 benchmarks/profile_kernels.py "$@" --device cuda >>"$p" 2>&1; tail -1 "$p"; }
  prof raster --subdiv 8 --views 4 --height 1200 --width 1600
  prof raster --subdiv 6 --views 4 --height 1024 --width 1024
  prof hashgrid --backend warp
  prof hashgrid --backend torch --rows 15
  prof mt --points 1000000 --backend tetgen
fi
if [ "$what" = demo ]; then
  rm -rf /tmp/demo_cuda  # a run that fails before --force replaces the directory must not hand back old metrics
  timeout ${DEMO_TIMEOUT:-300} python3 -m adele.train.cli --config configs/demo.yaml --device cuda --out /tmp/demo_cuda --force \
    2>&1 | tee "$out/demo_cuda.log" | grep -v '%|' | tail -25
  cp /tmp/demo_cuda/metrics.json "$out/demo_cuda_metrics.json" 2>/dev/null || echo "no metrics.json (run did not finish)"
fi
