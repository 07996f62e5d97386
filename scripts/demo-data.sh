#!/usr/bin/env bash
# The default demo datasets (the embedded default): a suburban source in SemanticKITTI format
# (hdl64), an urban target in nuScenes format (hdl32) and a third in PandaSet format (pandar64),
# each with its ground-truth store. Scale: DEMO_SEQUENCES / DEMO_FRAMES (per dataset), e.g.
#   DEMO_SCALE=4 scripts/demo-data.sh     # four times the frames
#   scripts/demo-data.sh kitti nuscenes   # only those named (make demo's pair)
#   scripts/demo-data.sh --sensor-matched # also the three sensor-matched controls
#   scripts/demo-data.sh --sensor-matched=kitti-as-nuscenes  # ... or those named (comma-separated)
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

CONTROLS="kitti-as-nuscenes kitti-as-pandaset nuscenes-as-pandaset"
MATCHED=""
NAMES=""
for arg in "$@"; do
  case $arg in
    kitti|nuscenes|pandaset) NAMES="$NAMES $arg" ;;
    --sensor-matched) MATCHED=$CONTROLS ;;
    --sensor-matched=*)
      MATCHED=${arg#--sensor-matched=}; MATCHED=${MATCHED//,/ }
      for name in $MATCHED; do
        case " $CONTROLS " in
          *" $name "*) ;;
          *) echo "demo-data: unknown sensor-matched control $name (known: $CONTROLS)" >&2; exit 2 ;;
        esac
      done ;;
    *) echo "demo-data: unknown argument $arg (known: kitti, nuscenes, pandaset," \
         "--sensor-matched[=NAME,...])" >&2; exit 2 ;;
  esac
done
NAMES=${NAMES:-kitti nuscenes pandaset}
wanted() { case " $NAMES $MATCHED " in *" $1 "*) return 0 ;; *) return 1 ;; esac; }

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
# Then kitti's worlds as the nuScenes and PandaSet sensors record them and nuscenes's as
# PandaSet's does, when asked: written as their sources are (the same classes, frame intervals
# and sequence names). A world's extent follows the longest range of the recording and
# ground-truth sensors, all three presets either way, so each control is its source's world
# to the byte (tests/synth/test_demo_data_script.py).
# Two generators at a time on two cores; `wait PID` propagates a failure.
pids=()
for world in "kitti suburban hdl64 semantickitti 5 50 1" \
             "nuscenes urban hdl32 nuscenes 6 40 2" \
             "pandaset urban pandar64 pandaset 5 30 3" \
             "kitti-as-nuscenes suburban hdl32 semantickitti 5 50 1" \
             "kitti-as-pandaset suburban pandar64 semantickitti 5 50 1" \
             "nuscenes-as-pandaset urban pandar64 nuscenes 6 40 2"; do
  # shellcheck disable=SC2086
  set -- $world
  wanted "$1" || continue
  if [ ${#pids[@]} = 2 ]; then wait "${pids[0]}"; pids=("${pids[1]}"); fi
  gen "$@" & pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done
echo "demo-data: done in $(( $(date +%s) - start )) s"
