#!/usr/bin/env bash
# Builds the CUDA kernel cache of configs/bench_dtu_scale.yaml for sm_90 (H100 / H200) on this GPU-less
# machine, with the device's own Warp (taken from the .devsite parts of pack_device_site.sh, so the module
# hashes match), and packs it as .devsite/k/kcache.tar.xz (~0.6 MB: the CUBINs and .meta files, without
# the generated .cu sources) for the lease's install call (call 1, which has ~1.6 MB to spare):
#   call 1: carry [".devsite/1", ".devsite/k"]: ... && mkdir -p /tmp/warpcache && python3 -c \
#     "import tarfile; tarfile.open('.devsite/k/kcache.tar.xz').extractall('/tmp/warpcache')" && ...
# The run's preload then loads the 14 modules instead of compiling them (29.3 s with 8 threads on the
# fourteenth round's H100, 19.4 s of it after the scene had loaded). Rebuild after any kernel change: a
# module whose hash differs is compiled on the device as before (nothing breaks, it is only slower).
# Usage, from the project root, after pack_device_site.sh: bash benchmarks/pack_kernel_cache.sh [CONFIG]
set -euo pipefail
root=$(git rev-parse --show-toplevel)
cd "$root"
cfg=${1:-configs/bench_dtu_scale.yaml}
py=${PYTHON:-.venv/bin/python}
ls .devsite/0/part.0 .devsite/1/part.1 >/dev/null || { echo "no .devsite parts: run pack_device_site.sh first" >&2; exit 1; }
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
cat .devsite/0/part.0 .devsite/1/part.1 | "$py" -c "
import sys, tarfile
with tarfile.open(fileobj=sys.stdin.buffer, mode='r|xz') as t:
    for m in t:
        if m.name.lstrip('./').startswith('warp/'):
            t.extract(m, '$tmp/site')"
PYTHONPATH="$tmp/site:$root" WARP_CACHE_PATH="$tmp/cache" "$py" -m adele.train.kernel_preload --config "$cfg" --arch 90
mkdir -p .devsite/k
(cd "$tmp/cache" && tar -cf - --exclude='*.cu' .) | xz -9 > .devsite/k/kcache.tar.xz
tree=$(git ls-files -z | xargs -0 stat -c %s | awk '{s+=$1} END {print s}')
call1=$(( $(stat -c %s .devsite/1/part.1) + $(stat -c %s .devsite/k/kcache.tar.xz) + tree ))
echo "kcache.tar.xz: $(stat -c %s .devsite/k/kcache.tar.xz) bytes; call 1 carries ~$call1 of $((64 * 1024 * 1024)) bytes"
[ "$call1" -lt $((64 * 1024 * 1024)) ] || echo "warning: call 1 would exceed 64 MiB; carry .devsite/k in a call of its own" >&2
