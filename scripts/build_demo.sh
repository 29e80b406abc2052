#!/usr/bin/env bash
# Rebuild every demo asset from scratch: collect the suite, train the depth encoder, train stage 1 once (in three
# parts: on EPISODES per task; continued on MORE_EPISODES per task after the collection has grown; then a short
# low-learning-rate finish that saves the moving average of its weights), then stage 2 for each variant from it,
# evaluate, and copy the shipped assets into guidedvla/assets/demo/.
#   bash scripts/build_demo.sh [RUN_DIR]      (resumable: rerun after an interruption)
# Knobs (environment), defaults = the shipped demo (docs/results.md): EPISODES (per task, 64), STAGE1 (10000 steps),
# MORE_EPISODES (per task, 128; equal to EPISODES skips stage 1b), STAGE1B (8000 steps), STAGE1C (4000 steps at
# peak learning rate 2e-4 with EMA 0.999 and a new sample seed; 0 skips it), STAGE2 (500 steps),
# DEPTH_STEPS (600), EVAL_EPISODES (10 per task in-domain, three times: seeds 100000+, 100010+ and 100020+;
# 2 per task and knob for every variant under level-1 perturbations), REPLAN (actions executed per chunk, 2),
# VARIANTS ("pi0 object skill depth all mixture"), THREADS (torch threads; 1 is faster on a busy 2-core machine).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${1:-runs/demo}
EPISODES=${EPISODES:-64}
STAGE1=${STAGE1:-10000}
MORE_EPISODES=${MORE_EPISODES:-128}
STAGE1B=${STAGE1B:-8000}
STAGE1C=${STAGE1C:-4000}
REPLAN=${REPLAN:-2}
STAGE2=${STAGE2:-500}
DEPTH_STEPS=${DEPTH_STEPS:-600}
EVAL_EPISODES=${EVAL_EPISODES:-10}
VARIANTS=${VARIANTS:-"pi0 object skill depth all mixture"}
THREADS=${THREADS:-1}
PERTURB=camera:1,robot_init:1,language:1,lighting:1,texture:1,noise:1,layout:1,distractors:1
export MUJOCO_GL=egl LP_NUM_THREADS=0
G=.venv/bin/guidedvla
mkdir -p "$RUN"

$G collect --suite mt8 --episodes "$EPISODES" --out "$RUN/data" --workers 2
[ -f "$RUN/depth_encoder.safetensors" ] || $G train-depth --data "$RUN/data" --out "$RUN/depth_encoder.safetensors" \
  --steps "$DEPTH_STEPS"
# stage 1 once (plain flow matching), shared by every variant: 1a on the first EPISODES per task ...
BASE=$RUN/stage1/stage1/model.safetensors
$G train --config demo --data "$RUN/data" --out "$RUN/stage1" --variant pi0 --stage1-steps "$STAGE1" \
  --stage2-steps 0 --threads "$THREADS"
# ... then 1b: the collection grown to MORE_EPISODES per task (a resumed collect adds only the new seeds), and
# stage 1 continued from 1a's weights with a fresh warmup and cosine
if [ "$MORE_EPISODES" -gt "$EPISODES" ]; then
  $G collect --suite mt8 --episodes "$MORE_EPISODES" --out "$RUN/data" --workers 2
  $G train --config demo --data "$RUN/data" --out "$RUN/stage1b" --variant pi0 --stage1-init "$BASE" \
    --stage1-steps "$STAGE1B" --stage2-steps 0 --threads "$THREADS"
  BASE=$RUN/stage1b/stage1/model.safetensors
fi
# ... then 1c: the same data at a lower peak learning rate, saving the moving average of the weights (a new
# sample seed, or it would replay 1b's batches)
if [ "$STAGE1C" -gt 0 ]; then
  $G train --config demo --data "$RUN/data" --out "$RUN/stage1c" --variant pi0 --stage1-init "$BASE" \
    --stage1-steps "$STAGE1C" --lr 2e-4 --stage1-ema 0.999 --sample-seed 1 --stage2-steps 0 --threads "$THREADS"
  BASE=$RUN/stage1c/stage1/model.safetensors
fi
ev() {  # variant, result name, then eval arguments; skipped when the result exists
  [ -f "$RUN/$2.json" ] || $G eval --ckpt "$RUN/$1/model.safetensors" --suite mt8 --replan-every "$REPLAN" \
    --out "$RUN/$2.json" "${@:3}"
}
for v in $VARIANTS; do
  $G train --config demo --data "$RUN/data" --out "$RUN/$v" --variant "$v" --stage2-steps "$STAGE2" \
    --depth-encoder "$RUN/depth_encoder.safetensors" --threads "$THREADS" --init "$BASE"
  ev "$v" "eval_$v" --episodes "$EVAL_EPISODES"
  ev "$v" "perturb_$v" --episodes 2 --perturb "$PERTURB"
done
# 2 x EVAL_EPISODES more in-domain seeds per task for every variant (results_table.py pools them with the first)
for v in $VARIANTS; do
  ev "$v" "eval_$v.more" --episodes "$EVAL_EPISODES" --seed $((100000 + EVAL_EPISODES))
  ev "$v" "eval_$v.more2" --episodes "$EVAL_EPISODES" --seed $((100000 + 2 * EVAL_EPISODES))
done
.venv/bin/python scripts/results_table.py "$RUN"/eval_*.json "$RUN"/perturb_*.json
# grounding and probes on held-out scenes (seeds 50000+, never trained on)
$G collect --suite mt8 --episodes 2 --seed 50000 --out "$RUN/heldout" --workers 2
[ -f "$RUN/report_heldout/results.json" ] || .venv/bin/guidedvla-probe report --ckpt "$RUN/all/model.safetensors" \
  --compare "$RUN/pi0/model.safetensors" --data "$RUN/heldout" --out "$RUN/report_heldout" --quiet

DEST=guidedvla/assets/demo
mkdir -p "$DEST"
cp "$RUN/pi0/model.safetensors" "$DEST/pi0.safetensors"
cp "$RUN/all/model.safetensors" "$DEST/guidedvla.safetensors"
cp "$RUN/depth_encoder.safetensors" "$DEST/depth_encoder.safetensors"
.venv/bin/python -m guidedvla.demo_episodes "$RUN/data" "$DEST/episodes"
du -sh "$DEST"
