#!/usr/bin/env bash
# Build the wheel, install it into a fresh venv without torch and SB3, and run the
# installed service and evaluation from an empty directory (scripts/wheel_smoke.py).
# Run by .ci/run after make test; locally: make wheel-smoke.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3.11}"
WORK="$(mktemp -d /tmp/g1reach-wheel.XXXXXX)"
trap 'rm -rf "$WORK"' EXIT
echo "wheel smoke: building the wheel into $WORK/dist"
# from a copy of the tracked files: setuptools' build/ keeps modules deleted from the tree
mkdir -p "$WORK/src"
git ls-files -z | xargs -0 cp --parents -t "$WORK/src"
"$PYTHON" -m pip wheel -q --no-deps -w "$WORK/dist" "$WORK/src"
WHEEL="$(ls "$WORK"/dist/g1reach-*.whl)"
echo "wheel smoke: $(basename "$WHEEL") ($(du -k "$WHEEL" | cut -f1) KiB); installing into a fresh venv"
"$PYTHON" -m venv "$WORK/venv"
"$WORK/venv/bin/python" -m pip install -q --upgrade pip
# the lock pins versions; torch and SB3 are in it (the train extra) but nothing installs them here
"$WORK/venv/bin/python" -m pip install -q "$WHEEL" -c requirements.lock
mkdir -p "$WORK/run"
cd "$WORK/run"
env -u PYTHONPATH "$WORK/venv/bin/python" "$OLDPWD/scripts/wheel_smoke.py"
