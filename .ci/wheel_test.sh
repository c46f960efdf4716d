#!/usr/bin/env bash
# make wheel-test: build adele's wheel, install it into a fresh venv (CPU torch pinned first) and run the
# demo config for a few iterations from an empty directory, so that an installed package -- not the
# checkout -- is what runs (packaged configs, the generated demo scene, no file read from the repo).
#   .ci/wheel_test.sh [PYTHON] [TORCH]      (defaults: python3, torch==2.13.0)
set -euo pipefail
PY=${1:-python3}
TORCH=${2:-torch==2.13.0}
REPO=$(cd "$(dirname "$0")/.." && pwd)
TMP=$(mktemp -d "${TMPDIR:-/tmp}/adele-wheel-test.XXXXXX")
cleanup() { local t=$(date +%s); rm -rf "$TMP"; echo "wheel-test: cleanup $(($(date +%s) - t)) s"; }
trap cleanup EXIT
t0=$(date +%s)
ISOLATION=
"$PY" -c "import setuptools" 2>/dev/null && ISOLATION=--no-build-isolation  # else pip fetches setuptools
"$PY" -m pip wheel --no-deps --quiet $ISOLATION -w "$TMP/dist" "$REPO"
tb=$(date +%s)
WHEEL=$(ls "$TMP"/dist/adele-*.whl)
"$PY" - "$WHEEL" <<'PYEOF'
import sys, zipfile
names = zipfile.ZipFile(sys.argv[1]).namelist()
cfgs = [n for n in names if n.startswith("adele/configs/") and n.endswith(".yaml")]
assert "adele/configs/demo.yaml" in cfgs, f"{sys.argv[1]}: no adele/configs/demo.yaml in the wheel"
print(f"wheel-test: {sys.argv[1].rsplit('/', 1)[-1]}: {len(names)} files, {len(cfgs)} packaged configs")
PYEOF
"$PY" -m venv "$TMP/venv"
# --no-compile: no .pyc for the thousands of modules of torch & co. (they compile on import, as needed)
"$TMP/venv/bin/python" -m pip install --quiet --no-compile $TORCH
"$TMP/venv/bin/python" -m pip install --quiet --no-compile "$WHEEL"
t1=$(date +%s)
mkdir "$TMP/empty"
cd "$TMP/empty"
# the installed package, not the checkout, is imported; the demo scene is generated into this directory
export ADELE_CACHE="$TMP/empty/cache"
"$TMP/venv/bin/python" -c "import adele, sys; p = adele.__file__; assert p.startswith('$TMP/venv/'), p; print('wheel-test: adele from', p)"
"$TMP/venv/bin/adele-train" --list-configs | grep -q "^  demo "
"$TMP/venv/bin/adele-process" --help > /dev/null
"$TMP/venv/bin/adele-train" --config demo --device cpu --out "$TMP/empty/run" train.iterations=5
for f in config.yaml mesh.ply metrics.json curves.png; do
    test -s "$TMP/empty/run/$f" || { echo "wheel-test: $TMP/empty/run/$f missing" >&2; exit 1; }
done
if grep -rqs "$REPO" "$TMP/empty/run"/*.json "$TMP/empty/run/config.yaml"; then
    echo "wheel-test: the run refers to the checkout $REPO" >&2; exit 1
fi
t2=$(date +%s)
echo "wheel-test: passed (wheel build $((tb - t0)) s, venv + install $((t1 - tb)) s, 5-iteration demo $((t2 - t1)) s)"
