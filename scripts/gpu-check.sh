#!/usr/bin/env bash
# The device check (at most ~8 minutes on one GPU): the gpu model preset trains 200 steps of
# adaptlps with bf16 autocast on toy shards, evaluates, and with 2+ GPUs runs 2-process DDP.
#   scripts/gpu-check.sh [OUT]      (OUT defaults to $OUT when set, else runs/gpu-check)
# Runs from the repository without installing it: when `adaptlps` does not import, the three
# package folders are linked into a namespace folder on PYTHONPATH, and wheels carried in .whl/
# (zarr and what it needs, absent from the device image) are unpacked there first.
set -euo pipefail
cd "$(dirname "$0")/.."
DEST=${1:-${OUT:-runs/gpu-check}}
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] && [ -z "${PYTHON:-}" ] && PY=.venv/bin/python
if ! "$PY" -c "import adaptlps.train.loop" 2>/dev/null; then
  site=${TMPDIR:-/tmp}/adaptlps-site
  mkdir -p "$site/adaptlps"
  if compgen -G ".whl/*.whl" >/dev/null; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --target "$site" .whl/*.whl
  fi
  for p in shared preprocess train bench; do ln -sfn "$PWD/$p" "$site/adaptlps/$p"; done
  export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
fi
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
export PYTHONUNBUFFERED=1
timeout 480 "$PY" scripts/gpu_check.py "$DEST" "${@:2}"
