#!/usr/bin/env bash
# Runs on the GPU machine (README "Performance"): paper-scale profiles of configs/bench_dtu_scale.yaml
# (1600x1200, 49 views) with the stage table, the top device ops and the timer-free step time, plus the
# Warp Delaunay / TetGrid repair checks on CUDA. Output under $OUT (or ./out).
# Usage: SCENE=<generated bench_dtu_scale scene dir> bash benchmarks/gpu_paper.sh [grid|sweep|profile|ab|delaunay|copies|all]
# (SCENE is optional: without it the scene is generated on the fly, ~1.5 min of CPU time).
set -u
what=${1:-all}
out=${OUT:-out}
mkdir -p "$out"
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/warpcache} PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$out/gpu.txt"
scene=()
[ -n "${SCENE:-}" ] && scene=("data.path=$SCENE")
log="$out/paper.log"
if [ "$what" = grid ] || [ "$what" = all ]; then
  timeout ${TEST_TIMEOUT:-200} python3 -m pytest -q -p no:cacheprovider tests/test_tetgrid.py tests/test_delaunay_warp.py \
    -k "cuda" 2>&1 | tail -5 | tee -a "$log"
  timeout ${BENCH_TIMEOUT:-150} python3 benchmarks/bench_tetgrid.py --repair --grid-points ${GRID_POINTS:-1000000} \
    --device cuda 2>>"$out/paper.err" | tee -a "$out/paper.jsonl"
fi
if [ "$what" = sweep ] || [ "$what" = all ]; then
  timeout ${BENCH_TIMEOUT:-150} python3 benchmarks/bench_hashgrid.py --device cuda --backend warp --size large --sweep \
    --no-mem --count 2>>"$out/paper.err" | tee -a "$out/paper.jsonl"
fi
if [ "$what" = profile ] || [ "$what" = all ]; then
  prof() {  # name, then adele-profile arguments
    local n=$1; shift
    echo "## $n: $*" | tee -a "$log"
    timeout ${PROFILE_TIMEOUT:-200} python3 -m adele.train.profile --config configs/bench_dtu_scale.yaml --device cuda \
      --json "$out/profile_$n.json" "$@" "${scene[@]}" 2>&1 | grep -v "^\s*$" | tee -a "$log" | tail -60
  }
  # hybrid phase, window over the rebuild at iteration 100 (Warp Delaunay with repair)
  prof hybrid_warpgrid --at 97 --warmup 2 --steps 6 --free-steps 4 --top ${TOP:-25} grid.backend=warp grid.repair=true
  # the same with the shading MLPs in bf16
  prof hybrid_bf16 --at 97 --warmup 2 --steps 3 --free-steps 4 grid.backend=warp grid.repair=true model.shade_precision=bfloat16
  # mesh-only phase (volumetric branch faded out)
  prof mesh_warpgrid --at 3100 --warmup 2 --steps 4 --free-steps 4 grid.backend=warp grid.repair=true
  # small-batch variant (1 image per batch, accumulation 4)
  prof small_batch --at 97 --warmup 2 --steps 6 --free-steps 4 grid.backend=warp grid.repair=true train.batch_images=1
fi
if [ "$what" = ab ]; then
  # A/B of the sixth round's step-time changes in one call, timer-free steps only (--free-steps). The
  # sixth round's H100 figures (README) came from the first three variants at commit 30ccab6, where
  # bench_dtu_scale.yaml did not yet set tf32 / shade_budget / cull_backfaces:
  #   base       per-lane hash-grid scatter (ADELE_HASHGRID_AGG=0), FP32 matmuls, no culling, no budget
  #   agg        + warp-aggregated scatter (the CUDA default)
  #   agg_tf32   + train.tf32
  #   default    bench_dtu_scale.yaml as it is (agg, tf32, shade budget, back-face culling)
  # TRAIN=K trains K real steps before the fast-forward (adele-profile --train; without it the window
  # profiles the untrained sphere). Hybrid phase at 150; AB_MESH=1: also base / default in the mesh-only
  # phase at 3100. Everything goes to paper.log (stage tables, step times, peaks), keeping the outputs
  # within the device tool's 8 files.
  off="train.tf32=false render.cull_backfaces=false render.shade_budget=0"
  abprof() {  # name, env assignment (or -), adele-profile arguments
    local n=$1 e=$2; shift 2
    echo "## $n ($e): $*" | tee -a "$log"
    env ${e/#-/ADELE_AB=1} timeout ${PROFILE_TIMEOUT:-200} python3 -m adele.train.profile --config configs/bench_dtu_scale.yaml \
      --device cuda --warmup 2 --steps 1 ${TRAIN:+--train $TRAIN} "$@" "${scene[@]}" 2>&1 | grep -v "^\s*$" \
      | tee -a "$log" | grep -E "step without|peak memory"
  }
  abprof hybrid_base ADELE_HASHGRID_AGG=0 --at 150 --free-steps 6 $off
  abprof hybrid_agg - --at 150 --free-steps 6 $off
  abprof hybrid_agg_tf32 - --at 150 --free-steps 6 $off train.tf32=true
  abprof hybrid_default - --at 150 --free-steps 6
  if [ -n "${AB_MESH:-}" ]; then
    abprof mesh_base ADELE_HASHGRID_AGG=0 --at 3100 --free-steps 6 $off
    abprof mesh_default - --at 3100 --free-steps 6
  fi
fi
if [ "$what" = delaunay ]; then
  # adaptive point grid A/B on a trained grid's density (benchmarks/data/demo_grid_it1000.npy upsampled to
  # 1M points: the s7 run's builds took 2.2-3.6 s and repairs 1.1-1.3 s once its grid had crowded so), then
  # the same for uniform points, and the search-work counters on the GPU. Ninth round, H100, trained grid at
  # 1M: full build 1.26 s off, 6.81 s on (docs/performance.md); the repairs were not timed then
  for a in "" --adaptive; do
    timeout ${BENCH_TIMEOUT:-150} python3 benchmarks/bench_delaunay.py --device cuda --points 1000000 --repeat 2 \
      --scipy-max 0 --adam-lr 1e-4 --points-file benchmarks/data/demo_grid_it1000.npy $a 2>>"$out/paper.err" \
      | tee -a "$out/delaunay.jsonl"
    timeout ${BENCH_TIMEOUT:-150} python3 benchmarks/bench_delaunay.py --device cuda --points 1000000 --repeat 2 \
      --scipy-max 0 --adam-lr 1e-4 $a 2>>"$out/paper.err" | tee -a "$out/delaunay.jsonl"
  done
  timeout ${BENCH_TIMEOUT:-150} python3 benchmarks/diag_delaunay_cost.py --device cuda --dist cube --points 1000000 \
    --points-file benchmarks/data/demo_grid_it1000.npy 2>>"$out/paper.err" | tee -a "$out/delaunay.jsonl"
fi
if [ "$what" = copies ]; then
  # bytes written by concatenations / copies per call site, one hybrid and one mesh-only step
  for at in 97 3100; do
    timeout ${PROFILE_TIMEOUT:-200} python3 benchmarks/diag_copies.py --config configs/bench_dtu_scale.yaml --device cuda \
      --at $at --top 30 "${scene[@]}" 2>>"$out/paper.err" | tee -a "$out/copies.jsonl"
  done
fi
tail -20 "$out/paper.err" 2>/dev/null
