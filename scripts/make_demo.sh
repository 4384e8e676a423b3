#!/usr/bin/env bash
# `make demo`: the project's own example photos -> real pycolmap SfM -> fly-through video,
# contact sheet and featured points.
#
#   scripts/make_demo.sh                  # writes examples/demo_photos/ and out/demo*
#   OUT=elsewhere FRAMES=120 SIZE=320x240 scripts/make_demo.sh   (the defaults keep it under 10 min on 2 CPU cores)
#
# The shipped weights (pointweave/weights/cpu.pt) render it, or CHECKPOINT=path; only when neither
# exists does the model run with seeded random weights (--untrained), and the script says so.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-out}
PHOTOS=${PHOTOS:-examples/demo_photos}
FRAMES=${FRAMES:-90}
SIZE=${SIZE:-}  # empty: the photos' aspect at the encode size (256x192 for these 4:3 photos)
FPS=${FPS:-24}
# auto: the photos follow an arc through a room, so auto flies a smooth path through them (an orbit
# only for captures all the way round); every frame is rendered from the photos nearest to it.
TRAJECTORY=${TRAJECTORY:-auto}
SEED=${SEED:-0}

start=$(date +%s)
echo "== 1/2 example photos: 24 procedural room photos -> $PHOTOS"
"$PY" scripts/make_demo_photos.py "$PHOTOS" --seed "$SEED" --num 24 --size 480 640

weights=()
if [[ -n "${CHECKPOINT:-}" ]]; then
  weights=(--checkpoint "$CHECKPOINT")
elif [[ ! -f pointweave/weights/cpu.pt ]]; then
  echo "!! no trained weights shipped yet (pointweave/weights/cpu.pt): running with --untrained random weights"
  weights=(--untrained)
fi

size=()
[[ -n "$SIZE" ]] && size=(--size "$SIZE")
echo "== 2/2 pointweave flythrough (pycolmap ingest, per-frame context, $FRAMES frames${SIZE:+ at $SIZE})"
"$PY" -m pipelines.cli flythrough "$PHOTOS" -o "$OUT/demo.mp4" --ply "$OUT/demo_points.ply" \
  --scene-dir "$OUT/demo_scene" --reingest --frames "$FRAMES" "${size[@]}" --fps "$FPS" --trajectory "$TRAJECTORY" \
  --overwrite "${weights[@]}"

"$PY" - "$OUT/demo.mp4" <<'PY'
import sys
from pipelines.render.video import read_video_info
info = read_video_info(sys.argv[1])
print(f"check: {sys.argv[1]}: {info['frames']} frames, {info['codec']}, {info['width']}x{info['height']} "
      f"at {info['fps']:g} fps")
PY
echo "done in $(( $(date +%s) - start )) s: $OUT/demo.mp4, $OUT/demo_contact.png (frames above their nearest photo),"
echo "  $OUT/demo_support.png, $OUT/demo_points.ply"
