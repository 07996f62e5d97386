#!/usr/bin/env bash
# The default demo datasets (the embedded default): a suburban source in SemanticKITTI format
# (hdl64), an urban target in nuScenes format (hdl32) and a third in PandaSet format (pandar64),
# each with its ground-truth store. Scale: DEMO_SEQUENCES / DEMO_FRAMES (per dataset), e.g.
#   DEMO_SCALE=4 scripts/demo-data.sh     # four times the frames
#   scripts/demo-data.sh --sensor-matched # also the benchmark's sensor-matched controls
# The sensor-matched controls are a source's worlds (same seeds, same trajectories, so the same
# scenes) recorded by a target's sensor, in the source's format (so with the source's classes):
# what a perfect virtual scan of the source would be, the benchmark's bound on any sensor
# adaptation.
# A dataset is regenerated only when its completion stamp is missing or was written by other
# generator code (the stamp holds a hash of the world's sources), so an interrupted run resumes
# and a changed world is not silently reused; a failed generator fails the script.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
OUT=${DEMO_DIR:-data/demo}
SCALE=${DEMO_SCALE:-1}
mkdir -p "$OUT"

# The generator's code: the synthetic world, its writers, and the sensor and label definitions.
WORLD=$(cat preprocess/synth/*.py shared/sensors.py shared/labels.py | sha256sum | cut -c1-16)

MATCHED=0
for arg in "$@"; do
  case $arg in
    --sensor-matched) MATCHED=1 ;;
    *) echo "demo-data: unknown argument $arg (known: --sensor-matched)" >&2; exit 2 ;;
  esac
done

gen() {  # name style sensor format sequences frames seed
  local name=$1 dir="$OUT/$1" stamp="$OUT/.$1.complete"
  local want="world=$WORLD args=$2,$3,$4,$5,$(( $6 * SCALE )),$7"
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    echo "demo-data: $dir is up to date"
    return 0
  fi
  rm -rf "$dir" "$stamp"
  "$BIN/adaptlps-synth" "$dir" --style "$2" --sensor "$3" --format "$4" \
    --sequences "$5" --frames $(( $6 * SCALE )) --seed "$7" --quiet
  echo "$want" > "$stamp"
  echo "demo-data: wrote $dir"
}

start=$(date +%s)
# The last sequence of each is its validation split (pipelines.toml: val = "last"); the others
# train: 200 kitti scans (4 worlds x 50 frames, 29-40 m of road each), 200 nuscenes keyframes,
# 120 pandaset scans. Kitti in-domain, validated on two held-out sequences after 1,600 steps:
# PQ 36.4 from one training sequence, 39.1 from four (PQ_th 16.6 -> 19.8).
# Two generators at a time on two cores; `wait PID` propagates a failure.
gen kitti suburban hdl64 semantickitti 5 50 1 & k=$!
gen nuscenes urban hdl32 nuscenes 6 40 2 & n=$!
wait $k; wait $n
gen pandaset urban pandar64 pandaset 5 30 3
if [ "$MATCHED" = 1 ]; then
  # kitti's worlds as the nuScenes and PandaSet sensors record them, nuscenes's as PandaSet's
  # does; written as their sources are (the same classes, frame intervals and sequence names).
  # A world's extent follows the longest range of the recording and ground-truth sensors, all
  # three presets either way, so each world is its source's to the byte
  # (tests/synth/test_demo_data_script.py).
  gen kitti-as-nuscenes suburban hdl32 semantickitti 5 50 1 & k=$!
  gen kitti-as-pandaset suburban pandar64 semantickitti 5 50 1 & p=$!
  wait $k; wait $p
  gen nuscenes-as-pandaset urban pandar64 nuscenes 6 40 2
fi
echo "demo-data: done in $(( $(date +%s) - start )) s"
