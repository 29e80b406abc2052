#!/usr/bin/env bash
# Rebuild every demo asset from scratch: collect the suite, train the depth encoder, train stage 1 once, then
# stage 2 for each variant, evaluate, and copy the shipped assets into guidedvla/assets/demo/.
#   bash scripts/build_demo.sh [RUN_DIR]      (resumable: rerun after an interruption)
# Knobs (environment): EPISODES (per task, 12), STAGE1 (steps, 3000), STAGE2 (steps, 1500), EVAL_EPISODES (10),
# VARIANTS ("pi0 object skill depth all mixture"), THREADS (torch threads, 1 on a busy machine).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${1:-runs/demo}
EPISODES=${EPISODES:-12}
STAGE1=${STAGE1:-3000}
STAGE2=${STAGE2:-1500}
EVAL_EPISODES=${EVAL_EPISODES:-10}
VARIANTS=${VARIANTS:-"pi0 object skill depth all mixture"}
THREADS=${THREADS:-0}
export MUJOCO_GL=egl LP_NUM_THREADS=0
G=.venv/bin/guidedvla
mkdir -p "$RUN"

$G collect --suite mt8 --episodes "$EPISODES" --out "$RUN/data" --workers 2
[ -f "$RUN/depth_encoder.safetensors" ] || $G train-depth --data "$RUN/data" --out "$RUN/depth_encoder.safetensors"
for v in $VARIANTS; do
  init=()
  [ -f "$RUN/stage1/stage1/model.safetensors" ] && init=(--init "$RUN/stage1/stage1/model.safetensors")
  if [ ${#init[@]} -eq 0 ]; then
    # the first variant trains stage 1 (shared by all) in its own folder
    $G train --config demo --data "$RUN/data" --out "$RUN/stage1" --variant pi0 --stage1-steps "$STAGE1" \
      --stage2-steps 0 --threads "$THREADS"
    init=(--init "$RUN/stage1/stage1/model.safetensors")
  fi
  $G train --config demo --data "$RUN/data" --out "$RUN/$v" --variant "$v" --stage2-steps "$STAGE2" \
    --depth-encoder "$RUN/depth_encoder.safetensors" --threads "$THREADS" "${init[@]}"
  [ -f "$RUN/eval_$v.json" ] || $G eval --ckpt "$RUN/$v/model.safetensors" --suite mt8 --episodes "$EVAL_EPISODES" \
    --out "$RUN/eval_$v.json"
done

DEST=guidedvla/assets/demo
mkdir -p "$DEST"
cp "$RUN/pi0/model.safetensors" "$DEST/pi0.safetensors"
cp "$RUN/all/model.safetensors" "$DEST/guidedvla.safetensors"
cp "$RUN/depth_encoder.safetensors" "$DEST/depth_encoder.safetensors"
.venv/bin/python -m guidedvla.demo_episodes "$RUN/data" "$DEST/episodes"
du -sh "$DEST"
