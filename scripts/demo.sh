#!/usr/bin/env bash
# The main job on the embedded default, end to end on this machine's CPUs:
#   synthetic demo worlds -> virtual scans and shards (kitti -> nuscenes) ->
#   adaptlps-train --method source-only, then --method adaptlps fine-tuned from it ->
#   adaptlps-eval of both on the target validation scans -> the PQ table side by side.
# Both runs follow a cosine schedule on 512-column crops: source-only from scratch with SGD
# (0.07, which moved the weights twice as far as AdamW 2e-3 and segmented more things on the
# demo pair's oracle), the adapting run fine-tuned with AdamW at 5e-4, at which 160 steps move
# the weights (Adam at 1e-4 for 80-120 steps capped each weight's change at 0.01, so only IMN's
# closed-form fit acted). The adapting run keeps target batch-norm
# statistics (target_bn=domain). Each run prints what it learned (weight movement, every loss
# term's first and last epoch, the OT plan's mass).
# The budget: 2,880 steps from scratch and 480 fine-tuning, an evaluation (model selection on
# source validation) every 240. Measured on 2 cores with the data already made: 2,400/400 steps
# (an evaluation every 80) took 14.4 min, adaptlps target PQ_th 9.8; 2,880/480 (every 240) 14.1
# min, PQ_th 10.3 (800/160: PQ_th 4.7); with PDC-Lite calibrated on training crops (c42be25)
# the 2,880/480 model scores PQ 21.0, PQ_th 10.2. From a fresh clone, setup and data add 4.2 min.
# From fresh clones on one machine (2 cores, its speed drifting 10-15% between runs): 24.6 min
# (source-only 804 s, fine-tuning 366 s), then with the Lovasz loss on the present classes'
# rows and only the two worlds it reads 21.9 min (678 s, 340 s), and with val_target=false
# 22.7 min (704 s, 336 s): adaptlps PQ 21.1, PQ_th 10.2 each time (the same models). On a
# faster 2-core machine (AVX-512) the same code takes 13.3 min from a fresh clone (source-only
# 399 s, fine-tuning 178 s) and trains other models, its float sums differing: adaptlps PQ 19.3,
# PQ_th 7.7 (source-only 6.9, 2.3), twice the same; thing PQ at this budget spreads over
# 8.9 +- 2.8 across seeds on the benchmark's pair.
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
  --set target_bn=domain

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
