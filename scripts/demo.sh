#!/usr/bin/env bash
# The main job on the embedded default, end to end on this machine's CPUs:
#   synthetic demo worlds -> virtual scans and shards (kitti -> nuscenes) ->
#   adaptlps-train --method source-only, then --method adaptlps fine-tuned from it ->
#   adaptlps-eval of both on the target validation scans -> the PQ table side by side.
# Both runs follow a cosine schedule on 512-column crops: source-only from scratch with SGD
# (0.07, which moved the weights twice as far as AdamW 2e-3 and segmented more things on the
# demo pair's oracle), the adapting run fine-tuned with AdamW at 5e-4, at which 480 steps move
# the weights (Adam at 1e-4 for 80-120 steps capped each weight's change at 0.01, so only IMN's
# closed-form fit acted). The adapting run normalises its target batches with the source's
# batch-norm statistics, in training and at evaluation (target_bn=source, so no PDC-Lite):
# README, "Batch norm". Each run prints what it learned (weight movement, every loss term's
# first and last epoch, the OT plan's mass).
# The budget: 2,880 steps from scratch and 480 fine-tuning, an evaluation (model selection on
# source validation) every 240. From a fresh clone on a 2-core AVX-512 machine: 14.0 min (setup
# 1.6, data 69 s, virtual scans 60 s, source-only 409 s, fine-tuning 193 s), adaptlps target PQ
# 25.4, PQ_th 15.4 (source-only 6.9, 2.3); a slower 2-core machine took 22-25 min at this
# budget with the previous recipe (target_bn=domain).
# Knobs (environment): DEMO_STEPS (source-only steps), DEMO_ADAPT_STEPS, DEMO_EPOCH_STEPS (steps
# between evaluations), DEMO_RUNS (output dir).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
RUNS=${DEMO_RUNS:-runs/demo}
STEPS=${DEMO_STEPS:-2880}
ADAPT_STEPS=${DEMO_ADAPT_STEPS:-480}
EPOCH=${DEMO_EPOCH_STEPS:-240}
start=$(date +%s)
stamp() { echo "== [$(( $(date +%s) - start )) s] $*"; }

stamp "1/5 synthetic demo datasets (the kitti and nuscenes worlds)"
scripts/demo-data.sh kitti nuscenes

stamp "2/5 virtual scans and shards: kitti (hdl64) rendered as nuscenes (hdl32)"
"$BIN/adaptlps-preprocess" virtual-scans --src kitti --tgt nuscenes --workers 2

# Fresh runs every time (the shards above are cached; training is not).
rm -rf "$RUNS"
# val_target=false: each epoch evaluates the source's validation scans (model selection) only;
# the target's numbers come from adaptlps-eval at the end (the same models either way).
common=(--set "steps_per_epoch=$EPOCH" --set progress=false --set workers=1 --set val_target=false
        --set source_dataset=kitti --set target_dataset=nuscenes
        --set crop_width=512 --set lr_schedule=cosine --set warmup_steps=20)

stamp "3/5 adaptlps-train --method source-only ($STEPS steps on the virtual scans)"
"$BIN/adaptlps-train" shards --method source-only "${common[@]}" \
  --set "epochs=$(( STEPS / EPOCH ))" --set "out_dir=$RUNS/source-only" --set optimizer=sgd

stamp "4/5 adaptlps-train --method adaptlps (fine-tuned from source-only, $ADAPT_STEPS steps)"
"$BIN/adaptlps-train" shards --method adaptlps "${common[@]}" \
  --set "epochs=$(( ADAPT_STEPS / EPOCH ))" --set "out_dir=$RUNS/adaptlps" \
  --set "init_from=$RUNS/source-only/best.pt" --set optimizer=adamw --set lr=5e-4 \
  --set target_bn=source --set pdc_lite=false

stamp "5/5 adaptlps-eval on the target validation scans"
for m in source-only adaptlps; do
  "$BIN/adaptlps-eval" "$RUNS/$m/best.pt" shards --json "$RUNS/$m/eval.json" > "$RUNS/$m/eval.txt"
done
echo
echo "Target (nuscenes-style, hdl32) validation PQ, all 16 classes of the common space:"
"$BIN/python" -m adaptlps.train.compare \
  "source-only=$RUNS/source-only/eval.json" "adaptlps=$RUNS/adaptlps/eval.json" \
  | tee "$RUNS/pq-table.md"
stamp "done; tables in $RUNS/*/eval.txt and $RUNS/pq-table.md"
