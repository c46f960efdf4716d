#!/usr/bin/env bash
# Runs on the GPU machine (README "Performance"): the full configs/bench_dtu_scale.yaml training run,
# split over several device calls. Each call trains for at most MAXMIN minutes, writes a checkpoint and
# stops; the next call (same warm machine, same RUN) resumes it. The last call evaluates. Logs and the
# final metrics go under $OUT (or ./out).
# Usage: SCENE=<generated scene dir> RUN=/tmp/run_full MAXMIN=8.5 [PROFILE_CKPT=4000] bash benchmarks/gpu_run.sh [overrides...]
set -u
out=${OUT:-out}
run=${RUN:-/tmp/run_full}
mkdir -p "$out"
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/warpcache} PYTHONUNBUFFERED=1
args=(--config configs/bench_dtu_scale.yaml --device cuda --out "$run" --max-minutes "${MAXMIN:-8.5}")
[ -n "${SCENE:-}" ] && args+=("data.path=$SCENE")
if ls "$run"/checkpoints/*.pt >/dev/null 2>&1; then
  args=(--device cuda --out "$run" --resume --max-minutes "${MAXMIN:-8.5}")
fi
python3 -m adele.train.cli "${args[@]}" "$@" >>"$run.log" 2>&1
rc=$?
grep -E "adele_progress: it [0-9]*[05]00 |time limit|resumed|done:|rebuild #|Error|error" "$run.log" | tail -40
cp "$run.log" "$out/run.log"
[ -f "$run/train.log" ] && cp "$run/train.log" "$out/train.log"  # progress lines with gpu_peak (torch high-water mark of the process so far, GiB)
[ -f "$run/metrics.json" ] && cp "$run/metrics.json" "$out/metrics.json"
[ -f "$run/history.json" ] && cp "$run/history.json" "$out/history.json"
# PROFILE_CKPT=IT (e.g. 4000): once the run has finished, profile a few steps from its checkpoint at that
# iteration (trained state: 1M points, ~1.9M triangles in the mesh phase), stage table + top device ops
if [ -n "${PROFILE_CKPT:-}" ] && [ -f "$run/metrics.json" ]; then
  ck=$(printf "%s/checkpoints/ckpt_%07d.pt" "$run" "$PROFILE_CKPT")
  timeout ${PROFILE_TIMEOUT:-150} python3 -m adele.train.profile --config "$run/config.yaml" --device cuda \
    --checkpoint "$ck" --warmup 1 --steps 3 --free-steps 4 --top 25 --json "$out/profile_ckpt.json" \
    ${SCENE:+data.path=$SCENE} > "$out/profile_ckpt.txt" 2>&1
  grep -E "^adele-profile|step without|peak memory" "$out/profile_ckpt.txt"
fi
echo "rc=$rc"
