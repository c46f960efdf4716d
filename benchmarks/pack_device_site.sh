#!/usr/bin/env bash
# Repacks the wheels of ../shared/device/carry-warp.sh (.devwheels/0..N, 4 zip-compressed parts of
# 45 MiB for warp-lang 1.19 + trimesh + openimageio) as ONE xz-compressed tar of the unpacked packages
# in 2 parts (.devsite/0, .devsite/1), so a GPU lease spends 2 calls on the install instead of 4.
# Measured here (tenth round): 154 MB of parts -> 105 MB (warp.so alone 109 -> ~81 MB); xz -9e takes
# ~4 min on this 2-core VM, unpacking ~10 s. warp/examples and warp/tests are left out.
#
# The first part is 40 MiB so that call 0 can also carry the generated paper-scale scene (.scene_dtu,
# 21.6 MB) within a call's 64 MiB (the working tree itself is ~2.5 MB):
#   call 0: carry [".devsite/0", ".scene_dtu"]:
#           mkdir -p /tmp/dw && cp .devsite/0/part.0 /tmp/dw/ && cp -r .scene_dtu /tmp/scene
#   call 1: carry [".devsite/1"]:
#           cp .devsite/1/part.1 /tmp/dw/ && cat /tmp/dw/part.0 /tmp/dw/part.1 | python3 -c \
#             "import sys, tarfile; tarfile.open(fileobj=sys.stdin.buffer, mode='r|xz').extractall('/tmp/site')" \
#           && export PYTHONPATH=/tmp/site:$PWD && python3 -c "import warp; warp.init()" && <work>
# (A detached run should run from a copy, e.g. `cp -r adele benchmarks configs /tmp/snap/`: the working
# tree is copied afresh into every call.)
# Usage, from the project root, after carry-warp.sh: bash benchmarks/pack_device_site.sh
set -euo pipefail
root=$(git rev-parse --show-toplevel)
cd "$root"
ls .devwheels/*/part.* >/dev/null 2>&1 || { echo "no .devwheels/*/part.*: run ../shared/device/carry-warp.sh first" >&2; exit 1; }
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
mkdir "$tmp/whl" "$tmp/stage"
cat $(ls .devwheels/*/part.* | sort -V) | tar -x -C "$tmp/whl"
for w in "$tmp"/whl/*.whl; do  # unzip keeps the files' modes; python's zipfile does not
  if command -v unzip >/dev/null; then unzip -q -o "$w" -d "$tmp/stage"; else python3 -m zipfile -e "$w" "$tmp/stage"; fi
done
rm -rf "$tmp/stage/warp/examples" "$tmp/stage/warp/tests"
tar -C "$tmp/stage" -cf - . | xz -9e -T2 > "$tmp/site.tar.xz"
grep -qx '/.devsite/' .git/info/exclude 2>/dev/null || echo '/.devsite/' >> .git/info/exclude
rm -rf .devsite && mkdir -p .devsite/0 .devsite/1
head -c $((40 * 1024 * 1024)) "$tmp/site.tar.xz" > .devsite/0/part.0
tail -c +$((40 * 1024 * 1024 + 1)) "$tmp/site.tar.xz" > .devsite/1/part.1
ls -l .devsite/0/part.0 .devsite/1/part.1
size1=$(stat -c %s .devsite/1/part.1)
[ "$size1" -le $((61 * 1024 * 1024)) ] || echo "warning: part 1 is $size1 bytes: with the working tree it may not fit one call (64 MiB)" >&2
