#!/usr/bin/env bash
# Runs on the GPU machine (README "Performance"): the full configs/bench_dtu_scale.yaml training run,
# split over several device calls. Each call trains for at most MAXMIN minutes, writes a checkpoint and
# stops; the next call (same warm machine, same RUN) resumes it. The last call evaluates. Logs and the
# final metrics go under $OUT (or ./out).
# Usage: SCENE=<generated scene dir> RUN=/tmp/run_full MAXMIN=8.5 [PROFILE_CKPT=4000] bash benchmarks/gpu_run.sh [overrides...]
# DETACH=1 (below): one detached training process instead, waited on by successive calls; keep WAIT plus
# the PROFILE_CKPT profile (up to PROFILE_TIMEOUT=150 s) inside a call's 600 s, or profile in a call of its
# own with PROFILE_ONLY=1 PROFILE_CKPT=4000.
#
# Lease checklist (what the ninth round's lost lease taught; a lease is 30 min of device time in all):
# - the goal names an H100, but the eleventh to thirteenth rounds ran on H200s (named H100 starts failed,
#   calls without a kind got H200s): name nvidia-h100-x1 in the first call (a failed start costs ~90 s; in
#   the fourteenth round the first one failed and a second one ~10 min later came; in the fifteenth, six
#   H100 and five H200 starts failed over two hours, 90-105 s of device time each for an H100 and 180-195 s
#   for an H200, and the run no longer fitted: it needs ~1,050 s with its install, so stop asking for it
#   once less than that plus one failed start is left);
# - a run whose time goal is missed needs its per-stage profile table: PROFILE_CKPT=4000 in the waiting
#   call that sees the run end (adele-profile on the trained state, up to PROFILE_TIMEOUT=150 s);
# - the fourteenth round's run waited 19.4 s for its cold kernel compile: build the sm_90 kernel cache here
#   first (benchmarks/pack_kernel_cache.sh, no GPU needed), carry .devsite/k with call 1 and pass
#   KCACHE=.devsite/k/kcache.tar.xz there (unpacked into $WARP_CACHE_PATH before the run starts; DETACH=1
#   only); report the run as one with a warm kernel cache ("kernels: ... ready in" in run.log says);
# - carry the wheels as the 2 parts of benchmarks/pack_device_site.sh (the scene travels with part 0),
#   not the 4 of carry-warp.sh: fewer calls before the run can start;
# - start the run in the call that installs the last wheel part, before any test or benchmark: the
#   run needs ~17 min, and a cold `pytest -k cuda` alone took over 130 s there;
# - copy the code and the scene to /tmp in that same call (`cp -r adele benchmarks configs /tmp/snap`,
#   `cp -r .scene_dtu /tmp/scene`) and run from there: the working tree is copied afresh into every call,
#   and carried paths do not stay on the machine for later calls that do not name them again;
# - wait with WAIT=280 or so rather than ~560: a call whose machine is taken back returns nothing, so
#   shorter calls bring the logs (train.log, history.json) back more often;
# - copy what each call brings back (files_at) into benchmarks/results/ right away and commit it: the
#   seventeenth round's H100 run (795 s) came back, but the VM was restarted during the next call and its
#   files were lost before they were copied, so only the figures read in the output survived;
# - tests, profiles and benchmarks after the run has finished, in what device time is left; but the
#   wheel-part calls before the install can run pure-torch work, costing only its own run time, e.g.
#   `python3 benchmarks/bench_shading_mlp.py --device cuda` (the per-sample MLPs alone, no Warp needed) or
#   `python3 -m pytest -q tests/test_sync_free.py` (its Warp-free tests check that the step's sync-free
#   replacements do not synchronise; ~10 s);
# - after the run, `benchmarks/diag_gpu_idle.py --config RUN/config.yaml --device cuda --checkpoint
#   RUN/checkpoints/ckpt_0004000.pt data.path=SCENE` shows where a trained step still leaves the GPU idle.
set -u
out=${OUT:-out}
run=${RUN:-/tmp/run_full}
mkdir -p "$out"
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/warpcache} PYTHONUNBUFFERED=1
fresh=(--config "${CONFIG:-configs/bench_dtu_scale.yaml}" --device "${DEV:-cuda}" --out "$run")  # a new run
[ -n "${SCENE:-}" ] && fresh+=("data.path=$SCENE")
args=("${fresh[@]}" --max-minutes "${MAXMIN:-8.5}")
if ls "$run"/checkpoints/*.pt >/dev/null 2>&1; then
  args=(--device "${DEV:-cuda}" --out "$run" --resume --max-minutes "${MAXMIN:-8.5}")
fi
if [ "${PROFILE_ONLY:-0}" = 1 ]; then
  rc=profile-only  # a finished run: only the PROFILE_CKPT profile below (its own call: ~1-2 min)
elif [ "${DETACH:-0}" = 1 ]; then
  # one training process for the whole run: the first call starts it in its own session (setsid: it
  # outlives the call while the machine stays warm, ~30 s between calls) and every call, this one too,
  # waits up to WAIT seconds for it; no --max-minutes, so no checkpoint / resume / second setup.
  # Usage: DETACH=1 SCENE=... RUN=... WAIT=560 bash benchmarks/gpu_run.sh [overrides...]; again to wait on.
  if [ ! -f "$run.pid" ]; then
    if [ -n "${KCACHE:-}" ]; then  # KCACHE=.devsite/k/kcache.tar.xz (pack_kernel_cache.sh): a warm kernel cache
      python3 -c "import sys, tarfile; tarfile.open(sys.argv[1]).extractall(sys.argv[2])" "$KCACHE" "$WARP_CACHE_PATH" \
        && echo "kernel cache $KCACHE unpacked into $WARP_CACHE_PATH"
    fi
    setsid nohup python3 -m adele.train.cli "${fresh[@]}" "$@" >>"$run.log" 2>&1 < /dev/null &
    echo $! > "$run.pid"
    echo "started pid $(cat "$run.pid")"
  fi
  pid=$(cat "$run.pid")
  t0=$(date +%s)
  while kill -0 "$pid" 2>/dev/null && [ $(( $(date +%s) - t0 )) -lt "${WAIT:-560}" ]; do sleep 5; done
  if kill -0 "$pid" 2>/dev/null; then
    rc=running
    grep -E "adele_progress" "$run/train.log" 2>/dev/null | tail -2
  else
    rc=$(grep -q "outputs in" "$run.log" && echo 0 || echo failed)
  fi
else
  python3 -m adele.train.cli "${args[@]}" "$@" >>"$run.log" 2>&1
  rc=$?
fi
grep -E "adele_progress: it [0-9]*[05]00 |time limit|resumed|done:|rebuild #|Error|error" "$run.log" | tail -40
cp "$run.log" "$out/run.log"
[ -f "$run/train.log" ] && cp "$run/train.log" "$out/train.log"  # progress lines with gpu_peak (torch high-water mark of the process so far, GiB)
[ -f "$run/metrics.json" ] && cp "$run/metrics.json" "$out/metrics.json"
[ -f "$run/history.json" ] && cp "$run/history.json" "$out/history.json"
# PROFILE_CKPT=IT (e.g. 4000): once the run has finished, profile a few steps from its checkpoint at that
# iteration (trained state: 1M points, ~1.9M triangles in the mesh phase), stage table + top device ops
if [ -n "${PROFILE_CKPT:-}" ] && [ -f "$run/metrics.json" ]; then
  ck=$(printf "%s/checkpoints/ckpt_%07d.pt" "$run" "$PROFILE_CKPT")
  timeout ${PROFILE_TIMEOUT:-150} python3 -m adele.train.profile --config "$run/config.yaml" --device "${DEV:-cuda}" \
    --checkpoint "$ck" --warmup 1 --steps 3 --free-steps 4 --top 25 --json "$out/profile_ckpt.json" \
    ${SCENE:+data.path=$SCENE} > "$out/profile_ckpt.txt" 2>&1
  grep -E "^adele-profile|step without|peak memory" "$out/profile_ckpt.txt"
fi
echo "rc=$rc"
