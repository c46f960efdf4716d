#!/usr/bin/env bash
# Runs on the GPU machine (see README "Performance"): the test suite with CUDA enabled, then the
# kernel benchmarks on the same card, one after the other. Output: JSON lines and logs under $OUT
# (or ./out). Usage: bash benchmarks/gpu_suite.sh [tests|bench|all|profile|demo|hashgrid]
# hashgrid: the Warp hash grid's kernel variants by device time (HG_CONFIGS, diag_hashgrid_overhead.py
# --configs) on random and coherent points (HG_T14=1: also with a 2^14 table, every level in L2), the
# step's host/device split at three sizes, bench_hashgrid.py, and (HG_NCU=1) Nsight Compute's
# throughput and memory sections of the hash-grid kernels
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
if [ "$what" = hashgrid ]; then
  d() { echo "## $*" >&2; timeout ${BENCH_TIMEOUT:-150} python3 benchmarks/diag_hashgrid_overhead.py --device cuda --repeat 20 "$@"; }
  cfgs=${HG_CONFIGS:-"rowpair=0;;rowpair=0;"}
  d --sizes 1048576 --configs "$cfgs" > "$out/hg_configs_random.jsonl"
  d --sizes 1048576 --configs "${HG_COHERENT:-rowpair=0;}" --points-kind coherent > "$out/hg_configs_coherent.jsonl"
  [ -n "${HG_T14:-}" ] && d --sizes 1048576 --configs "$cfgs" --log2-table 14 > "$out/hg_configs_t14.jsonl"
  d --sizes 1024,65536,1048576 > "$out/hg_overhead.jsonl"
  timeout ${BENCH_TIMEOUT:-150} python3 benchmarks/bench_hashgrid.py --device cuda --backend both --size both \
    ${HG_BENCH_CONFIG:+--config "$HG_BENCH_CONFIG"} > "$out/hg_bench.jsonl"
  if [ -n "${HG_NCU:-}" ]; then
    ncu=$(command -v ncu || ls /usr/local/cuda*/bin/ncu /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | head -1)
    timeout 200 "$ncu" --kernel-name regex:hashgrid_ --launch-skip 4 --launch-count 4 --section SpeedOfLight \
      --section MemoryWorkloadAnalysis_Tables python3 benchmarks/bench_hashgrid.py --device cuda --backend warp \
      --size large --repeat 1 --warmup 1 --no-mem > "$out/hg_ncu.txt" 2>&1
  fi
  tail -n 3 "$out"/hg_*.jsonl
fi
if [ "$what" = demo ]; then
  rm -rf /tmp/demo_cuda  # a run that fails before --force replaces the directory must not hand back old metrics
  timeout ${DEMO_TIMEOUT:-300} python3 -m adele.train.cli --config configs/demo.yaml --device cuda --out /tmp/demo_cuda --force \
    2>&1 | tee "$out/demo_cuda.log" | grep -v '%|' | tail -25
  cp /tmp/demo_cuda/metrics.json "$out/demo_cuda_metrics.json" 2>/dev/null || echo "no metrics.json (run did not finish)"
fi
