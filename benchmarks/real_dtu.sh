#!/usr/bin/env bash
# Real-data benchmark: the full paper schedule of configs/dtu.yaml on a NeuS-format folder (DTU scan,
# cameras_sphere.npz + image/ + mask/), every 8th view held out, on one GPU -- the path a user runs.
#
#   bash benchmarks/real_dtu.sh DATA_DIR [RUN_DIR] [section.key=value ...]
#   e.g. bash benchmarks/real_dtu.sh ../shared/data/dtu_scan24_800x600 runs/dtu24_800
#
# Environment: DEVICE (default cuda), PYTHON (default python3). Prints the wall time, where it went
# (benchmarks/run_timeline.py over the run's train.log), held-out PSNR / SSIM, faces, watertightness and
# peak memory, then one JSON line with the same figures (config, card, seconds).
set -euo pipefail
if [ $# -lt 1 ]; then
  sed -n 2,11p "$0"; exit 2
fi
data=$1; shift
run=${1:-runs/real_dtu_$(basename "$data")}
[ $# -gt 0 ] && shift
here=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-python3}
[ -d "$data" ] || { echo "real_dtu.sh: data folder not found: $data" >&2; exit 2; }
t0=$(date +%s.%N)
PYTHONPATH="$here${PYTHONPATH:+:$PYTHONPATH}" "$py" -m adele.train.cli --config "$here/configs/dtu.yaml" \
  --device "${DEVICE:-cuda}" --out "$run" --force "data.path=$data" data.test_every=8 "$@"
t1=$(date +%s.%N)
echo "== where the time went (benchmarks/run_timeline.py)"
"$py" "$here/benchmarks/run_timeline.py" "$run/train.log" --metrics "$run/metrics.json" | grep -v '^{' || true
"$py" - "$run" "$t0" "$t1" "$data" <<'EOF'
import json, os, sys
run, t0, t1, data = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
m = json.load(open(os.path.join(run, "metrics.json")))
pm = m.get("peak_memory") or {}
row = {"bench": "real_dtu", "config": "configs/dtu.yaml", "data": os.path.basename(os.path.normpath(data)),
       "card": m.get("device"),
       "wall_s": round(t1 - t0, 1), "setup_s": m.get("setup_time_s"), "train_s": m.get("wall_time_s"),
       "eval_s": m.get("eval_time_s"), "psnr": m.get("psnr"), "ssim": m.get("ssim"), "psnr_albedo": m.get("psnr_albedo"),
       "faces": m.get("num_faces"), "watertight": m.get("watertight"), "peak_memory": pm}
print("== result")
for k, v in row.items():
    print(f"{k:>12}: {v}")
print(json.dumps(row))
EOF
