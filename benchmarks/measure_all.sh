#!/usr/bin/env bash
# Every figure of the closing notes, from the shipped weights (or CHECKPOINT=path), into out/numbers/.
#
#   benchmarks/measure_all.sh all                    # everything, one after the other (~1 h on 2 CPU cores)
#   benchmarks/measure_all.sh eval_real adapt_curve  # named steps (list below)
#   benchmarks/measure_all.sh lane1 & benchmarks/measure_all.sh lane2   # two balanced halves side by side
#
# Steps: eval_real procedural procedural_consistent adapt_curve adapt_params depth_quality consistency budget
#        bench_model bench bench_flythrough extremes fidelity coverage context_bench real_split
# Each step is one process with one torch thread (OMP_NUM_THREADS=1), so two lanes can run side by
# side on a 2-core machine without inflating each other much; timings that matter are taken with
# process CPU time (--clock cpu) or are ratios measured within one run.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-out/numbers}
DATA=../shared/data
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MKL_NUM_THREADS=${MKL_NUM_THREADS:-1}
ck=()
[[ -n "${CHECKPOINT:-}" ]] && ck=(--checkpoint "$CHECKPOINT")
mkdir -p "$OUT"
FAILED=0

run() {  # run NAME CMD...: run, keep the log, say how long it took
  local name=$1; shift
  local t0
  t0=$(date +%s)
  echo "== $name: $*"
  # a failed step is reported and the others still run; the script exits 1 at the end
  "$@" > "$OUT/$name.log" 2>&1 || { echo "!! $name failed (see $OUT/$name.log)"; FAILED=1; return 0; }
  echo "   done in $(( $(date +%s) - t0 )) s -> $OUT/$name.log"
}

eval_real() {  # #5/#7/#9: the paper's protocol on four real sets, with the baselines, in one run
  run eval_real "$PY" -m pipelines.cli eval "$DATA/middlebury_templeRing" "$DATA/middlebury_templeSparseRing" \
    "$DATA/fox" "$DATA/llff_fern" -o "$OUT/eval_real" --size 256x256 --max-entries 10 --overwrite "${ck[@]}"
}
procedural() {  # #5: 50 held-out procedural scenes (seeds never trained on), as the generator makes them;
  # with the preset's default point budget and with every point (stride4: the model as trained)
  for size in 128 256; do
    run "procedural_${size}" "$PY" benchmarks/eval_procedural.py "${ck[@]}" --size "${size}x${size}" --num 50 \
      --json "$OUT/procedural_${size}.json"
    run "procedural_${size}_all" "$PY" benchmarks/eval_procedural.py "${ck[@]}" --size "${size}x${size}" --num 50 \
      --point-budget stride4 --json "$OUT/procedural_${size}_all.json"
  done
}
procedural_consistent() {  # the same scenes with one exposure per capture (targets' brightness predictable)
  for size in 128 256; do
    run "procedural_${size}_consistent" "$PY" benchmarks/eval_procedural.py "${ck[@]}" --size "${size}x${size}" \
      --num 50 --photometric consistent --json "$OUT/procedural_${size}_consistent.json"
    run "procedural_${size}_consistent_all" "$PY" benchmarks/eval_procedural.py "${ck[@]}" --size "${size}x${size}" \
      --num 50 --photometric consistent --point-budget stride4 --json "$OUT/procedural_${size}_consistent_all.json"
  done
}
adapt_curve() {  # #9: held-out PSNR after 0/15/60/240 s of adaptation
  run adapt_curve "$PY" benchmarks/adapt_curve.py --sets "$DATA/middlebury_templeRing" "$DATA/fox" \
    --checkpoints 0 15 60 240 -o "$OUT/adapt_curve" "${ck[@]}"
}
adapt_params() {  # #9: which parameters to adapt, by measurement
  run adapt_params "$PY" benchmarks/adapt_curve.py --sets "$DATA/middlebury_templeRing" \
    --params all renderer decoder --checkpoints 0 60 -o "$OUT/adapt_params" "${ck[@]}"
}
depth_quality() {  # #9: predicted temple depth vs SfM points
  run depth_quality "$PY" benchmarks/depth_quality.py -o "$OUT/depth_quality" "${ck[@]}"
}
consistency() {  # #7: roll / FOV / anisotropy / world-scale sweeps
  run consistency "$PY" benchmarks/consistency_sweep.py --sets "$DATA/middlebury_templeRing" "$DATA/fox" \
    "$DATA/llff_fern" --size 256 --triplets 2 -o "$OUT/consistency" "${ck[@]}"
}
budget() {  # #7: adaptive point budget, points kept and PSNR change per scene
  run budget "$PY" benchmarks/bench_budget.py --clock cpu --triplets 10 --cache "$OUT/.pointweave_scenes" -o "$OUT/budget.json" \
    "${ck[@]}"
}
bench_model() {  # #4: encode/render per 256² frame, stage shares, both presets
  run bench_model "$PY" benchmarks/bench_model.py --presets cpu paper --k 5 20 --size 256 --repeats 3 --threads 1 \
    --clock cpu
}
bench() {  # #7: the speed/accuracy grid, Pareto plot, --budget-ms
  run bench "$PY" -m pipelines.cli bench "$DATA/middlebury_templeRing" "$DATA/fox" "$DATA/llff_fern" \
    -o "$OUT/bench" --sizes 128 256 --clock cpu --budget-ms 500 --decoder-precisions float32 bfloat16 \
    --overwrite "${ck[@]}"
}
bench_flythrough() {  # #6: 120-frame temple fly-through time split, 1080p frame memory
  run bench_flythrough "$PY" benchmarks/bench_flythrough.py --frames 120 --size 256x256 --out "$OUT/flythrough" \
    "${ck[@]}"
}
extremes() {  # #7: NaN/inf count and PSNR across scale, FOV, anisotropy, roll, size, bf16
  run extremes "$PY" benchmarks/extremes_sweep.py -o "$OUT/extremes" "${ck[@]}"
}

fidelity() {  # #14: fly-through at held-out photos vs eval of the same photos from their 2 nearest inputs
  run fidelity "$PY" benchmarks/flythrough_fidelity.py "$DATA/middlebury_templeRing" "$DATA/middlebury_templeSparseRing" \
    "$DATA/fox" "$DATA/llff_fern" "$DATA/sacre_coeur/mapping" -o "$OUT/fidelity" "${ck[@]}"
}
coverage() {  # #14: where --trajectory auto goes, on every set and synthetic arcs
  run coverage "$PY" benchmarks/path_coverage.py "$DATA/middlebury_templeRing" "$DATA/middlebury_templeSparseRing" \
    "$DATA/fox" "$DATA/llff_fern" "$DATA/sacre_coeur/mapping" --arcs -o "$OUT/coverage"
}
context_bench() {  # #14: per-frame context vs one fixed set, CPU time per frame
  run context_bench "$PY" benchmarks/bench_context.py -o "$OUT/context_bench"
}
real_split() {  # #17: the held-out real captures (needs scripts/ingest_train.py's cached Scenes)
  run real_split "$PY" benchmarks/eval_real_split.py "${ck[@]}" -o "$OUT/real_split"
}

lane1() { budget; eval_real; procedural; adapt_curve; depth_quality; adapt_params; fidelity; }
lane2() { bench_model; consistency; procedural_consistent; bench; extremes; bench_flythrough; coverage; context_bench; }

[[ $# -gt 0 ]] || { sed -n '2,12p' "$0"; exit 2; }
for name in "$@"; do
  case $name in
    all) lane1; lane2 ;;
    lane1|lane2|eval_real|procedural|procedural_consistent|adapt_curve|adapt_params|depth_quality|consistency|budget|\
    bench_model|bench|bench_flythrough|extremes|fidelity|coverage|context_bench|real_split) "$name" ;;
    *) echo "unknown step $name" >&2; exit 2 ;;
  esac
done
exit $FAILED
