#!/usr/bin/env bash
# The ops' benchmarks in one go, as JSON lines (config, card, ms) appended to OUT_FILE.
#   bash benchmarks/run_all.sh cuda results.jsonl      # the sizes of the figures in docs/performance.md
#   bash benchmarks/run_all.sh cpu  results.jsonl      # CPU-sized workloads
# PYTHON (default python3) runs them; each benchmark's stderr goes to OUT_FILE.err.
set -euo pipefail
dev=${1:?usage: run_all.sh cpu|cuda OUT_FILE}
out=${2:?usage: run_all.sh cpu|cuda OUT_FILE}
here=$(cd "$(dirname "$0")" && pwd)
py=${PYTHON:-python3}
run() { echo "## $*" >&2; "$py" "$here/$1" "${@:2}" 2>>"$out.err" | grep '^{' >> "$out"; }
if [ "$dev" = cuda ]; then
  run bench_raster.py --device cuda --size large
  run bench_marching_tets.py --device cuda --points 1000000 --breakdown
  run bench_marching_tets.py --device cuda --points 250000
  run bench_offset.py --device cuda --size large
  run bench_hashgrid.py --device cuda --backend both --size both
  run bench_neus.py --device cuda --size large
  run bench_delaunay.py --device cuda --size large
else
  run bench_raster.py --device cpu
  run bench_marching_tets.py --device cpu
  run bench_offset.py --device cpu
  run bench_hashgrid.py --device cpu --backend warp --size small
  run bench_delaunay.py --device cpu
fi
echo "wrote $out" >&2
