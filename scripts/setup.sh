#!/usr/bin/env bash
# Set up adaptlps on a fresh machine: a virtual environment with everything installed.
# Idempotent: a second run only checks. Usage: scripts/setup.sh [VENV_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-.venv}
PY=${PYTHON:-python3}

# Open3D (the ray-casting backend pipelines.toml keeps for the benchmark) needs libusb at import.
if ! ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so.0"; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing Debian's libusb-1.0-0 (needed by Open3D)"
    (apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1) || \
      (apt-get update -qq >/dev/null && apt-get install -y -qq libusb-1.0-0 >/dev/null)
  else
    echo "setup: WARNING libusb-1.0-0 is missing and this is not root: Open3D will not import." >&2
    echo "setup: install it with: sudo apt-get install libusb-1.0-0" >&2
  fi
fi

stamp="$VENV/.adaptlps-installed"
if [ -f "$stamp" ] && [ "$stamp" -nt pyproject.toml ] && [ "$stamp" -nt scripts/setup.sh ]; then
  exit 0
fi
"$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
# torch first and pinned: 2.13.0 is the CPU build that lies on this machine's disk; an unpinned
# torch would pull a multi-GB CUDA build.
"$VENV/bin/python" -m pip install -q "torch==2.13.0"
"$VENV/bin/python" -m pip install -q -e ".[all]"
# The nuScenes devkit: the reference panoptic evaluator and the loader the synthetic layout is
# tested against. It pins numpy<2, so it is installed without its dependencies; the ones it
# needs are in the bench extra.
"$VENV/bin/python" -m pip install -q --no-deps "nuscenes-devkit==1.2.0"
touch "$stamp"
echo "setup: $VENV ready"
