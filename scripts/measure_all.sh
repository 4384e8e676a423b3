#!/usr/bin/env bash
# Every figure of the closing notes, from the shipped weights (or CHECKPOINT=path), into out/numbers/.
#
#   scripts/measure_all.sh accuracy   # #5/#9/#7 quality: procedural held-out, real sets, adaptation, depth, sweeps
#   scripts/measure_all.sh timing     # #4/#6/#7 speed: model bench, fly-through split + 1080p memory, bench, extremes
#   scripts/measure_all.sh all        # both (about an hour on 2 CPU cores)
#
# Each step is one process with one torch thread (OMP_NUM_THREADS=1), so two lanes can run side by
# side on a 2-core machine without inflating each other much; timings that matter are taken with
# process CPU time (bench_model --clock cpu) or are ratios measured in one run.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-out/numbers}
DATA=../shared/data
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MKL_NUM_THREADS=${MKL_NUM_THREADS:-1}
ck=()
[[ -n "${CHECKPOINT:-}" ]] && ck=(--checkpoint "$CHECKPOINT")
mkdir -p "$OUT"
lane=${1:-all}

step() {  # step NAME CMD...: run, keep the log, say how long it took
  local name=$1; shift
  local t0=$(date +%s)
  echo "== $name: $*"
  "$@" > "$OUT/$name.log" 2>&1 || { echo "!! $name failed (see $OUT/$name.log)"; return 1; }
  echo "   done in $(( $(date +%s) - t0 )) s -> $OUT/$name.log"
}

accuracy() {
  for size in 128 256; do
    for photo in realistic consistent; do
      step "procedural_${size}_${photo}" "$PY" scripts/eval_procedural.py "${ck[@]}" --size "${size}x${size}" \
        --num 50 --photometric "$photo" --json "$OUT/procedural_${size}_${photo}.json"
    done
  done
  step eval_real "$PY" -m pipelines.cli eval "$DATA/middlebury_templeRing" "$DATA/middlebury_templeSparseRing" \
    "$DATA/fox" "$DATA/llff_fern" -o "$OUT/eval_real" --size 256x256 --max-entries 10 --overwrite "${ck[@]}"
  step depth_quality "$PY" scripts/depth_quality.py -o "$OUT/depth_quality" "${ck[@]}"
  step adapt_params "$PY" scripts/adapt_curve.py --sets "$DATA/middlebury_templeRing" --params all renderer decoder \
    --checkpoints 0 60 -o "$OUT/adapt_params" "${ck[@]}"
  step adapt_curve "$PY" scripts/adapt_curve.py --sets "$DATA/middlebury_templeRing" "$DATA/fox" \
    --checkpoints 0 15 60 240 -o "$OUT/adapt_curve" "${ck[@]}"
  step consistency "$PY" scripts/consistency_sweep.py --sets "$DATA/middlebury_templeRing" "$DATA/fox" \
    "$DATA/llff_fern" --size 256 --triplets 2 -o "$OUT/consistency" "${ck[@]}"
  step budget "$PY" scripts/bench_budget.py --clock cpu --cache "$OUT/.pointweave_scenes" -o "$OUT/budget.json" "${ck[@]}"
}

timing() {
  step bench_model "$PY" scripts/bench_model.py --presets cpu paper --k 5 20 --size 256 --repeats 3 --threads 1 \
    --clock cpu
  step bench_flythrough "$PY" scripts/bench_flythrough.py --frames 120 --size 256x256 "${ck[@]}"
  step bench "$PY" -m pipelines.cli bench "$DATA/middlebury_templeRing" "$DATA/fox" "$DATA/llff_fern" -o "$OUT/bench" \
    --sizes 128 256 --clock cpu --budget-ms 500 --overwrite "${ck[@]}"
  step extremes "$PY" scripts/extremes_sweep.py -o "$OUT/extremes" "${ck[@]}"
}

case $lane in
  accuracy) accuracy ;;
  timing) timing ;;
  all) accuracy; timing ;;
  *) echo "usage: $0 accuracy|timing|all" >&2; exit 2 ;;
esac
