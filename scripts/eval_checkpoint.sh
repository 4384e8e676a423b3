#!/bin/bash
# Every real-data and procedural figure of issue #17's ablation table for one checkpoint, one thread:
#   held-out real captures (benchmarks/eval_real_split.py, 256², 8 gap-2 triplets each), the footprint-seam band
#   (benchmarks/seam_metric.py, 320x240), the context depth at SfM points by border distance (benchmarks/border_depth.py),
#   the shared sets (`pointweave eval`, 256², 10 triplets), 50 held-out
#   procedural scenes (128², one exposure per capture). Sacré-Cœur is sacre_coeur/mapping, ingested by SfM on
#   every call unless SACRE_SCENE names an ingested Scene of it (the README's figures: SACRE_SCENE=/work/cache/sets/sacre).
# usage: scripts/eval_checkpoint.sh CHECKPOINT NAME [OUT_ROOT]   -> OUT_ROOT/NAME/{real,seam,border,shared,proc.json}
# NO_POINTS=1: a sparse-depth model (cpu-sparse) is not given the Scenes' SfM points (procedural scenes have none)
# then: .venv/bin/python benchmarks/ablation_table.py OUT_ROOT/NAME ...
set -u
CK=$1; NAME=$2; ROOT=${3:-out/ablation}; O=$ROOT/$NAME
mkdir -p "$O"
export OMP_NUM_THREADS=1
PY=.venv/bin/python
D=${POINTWEAVE_DATA:-../shared/data}
SACRE=${SACRE_SCENE:-$D/sacre_coeur/mapping}
NP=""
[ "${NO_POINTS:-0}" = 1 ] && NP="--no-sparse-points"
$PY benchmarks/eval_real_split.py --checkpoint "$CK" --curve-label "$NAME" --no-shipped --no-nearest --sizes 256 $NP \
    -o "$O/real" > "$O/real.log" 2>&1 || echo "real split failed: $O/real.log"
$PY benchmarks/seam_metric.py --models "$NAME=$CK" $NP -o "$O/seam" > "$O/seam.log" 2>&1 || echo "seam failed: $O/seam.log"
$PY benchmarks/border_depth.py --models "$NAME=$CK" -o "$O/border" > "$O/border.log" 2>&1 || echo "border depth failed: $O/border.log"
$PY -m pipelines.cli eval "$D/middlebury_templeRing" "$D/middlebury_templeSparseRing" "$D/fox" "$D/llff_fern" "$SACRE" \
    -o "$O/shared" --size 256x256 --max-entries 10 --methods model --overwrite --checkpoint "$CK" $NP \
    > "$O/shared.log" 2>&1 || echo "shared sets failed: $O/shared.log"
$PY benchmarks/eval_procedural.py --checkpoint "$CK" --size 128x128 --num 50 --photometric consistent \
    --json "$O/proc.json" > "$O/proc.log" 2>&1 || echo "procedural failed: $O/proc.log"
echo "$CK" > "$O/DONE"
