#!/usr/bin/env bash
# One short accelerator check: the CUDA-marked tests, bench_model at 256² K=5/K=20, a 1080p
# frame and a 200-step training burst, synchronized timings, one JSON on stdout. Builds nothing.
#   scripts/device_check.sh                           # CUDA
#   scripts/device_check.sh --device cpu --dry-run    # tiny sizes: that the check runs (CI does this)
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"
[ -x "$PY" ] || PY=python3
# the packages from this checkout even where they are not pip-installed (a bare device machine)
# (and benchmarks/, for bench_model)
export PYTHONPATH="$PWD:$PWD/benchmarks${PYTHONPATH:+:$PYTHONPATH}"
exec "$PY" scripts/device_check.py "$@"
