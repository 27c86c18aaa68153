#!/usr/bin/env bash
# Build (once) and cache a Python 3.12 virtual environment with lerobot 0.6.1, used only by the
# LeRobot compatibility test: lerobot 0.6.1 needs Python >= 3.12 while the station runs on 3.11.
# Follows §11.3 of shared/reference/lerobot-v3-format.md. Idempotent: a stamp file written as the very
# last step marks a complete build; a venv without the stamp (half-built, interrupted) is rebuilt.
# Prints the venv's python path as the last line of stdout.
set -euo pipefail

VENV="${REFLEX_LEROBOT_VENV:-$HOME/.cache/reflex-station/lerobot-0.6.1-py312}"
PY312="${REFLEX_PYTHON312:-}"
if [[ -z "$PY312" ]]; then
  for cand in /root/.pyenv/versions/3.12.1/bin/python3.12 "$(command -v python3.12 || true)"; do
    if [[ -n "$cand" && -x "$cand" ]]; then PY312="$cand"; break; fi
  done
fi
STAMP="$VENV/.reflex-station-complete"
STAMP_CONTENT="lerobot[dataset]==0.6.1 torch==2.11.0 accelerate"

if [[ -f "$STAMP" && "$(cat "$STAMP")" == "$STAMP_CONTENT" && -x "$VENV/bin/python" ]]; then
  echo "$VENV/bin/python"
  exit 0
fi

if [[ -z "$PY312" ]]; then
  echo "build_venv.sh: no Python 3.12 interpreter found (set REFLEX_PYTHON312)" >&2
  exit 2
fi

echo "building lerobot 0.6.1 venv in $VENV with $PY312" >&2
rm -rf "$VENV"
mkdir -p "$(dirname "$VENV")"
"$PY312" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q -U pip >&2

# torch is 530 MB: download the wheel once into a cache next to the venv, then install from it.
WHEELS="$(dirname "$VENV")/wheels-py312"
mkdir -p "$WHEELS"
"$VENV/bin/python" -m pip download -q --no-deps torch==2.11.0 --python-version 3.12 \
  --only-binary=:all: -d "$WHEELS" >&2
"$VENV/bin/python" -m pip install -q --find-links "$WHEELS" "lerobot[dataset]==0.6.1" >&2
"$VENV/bin/python" -m pip install -q "accelerate>=1.14.0,<2.0.0" >&2
"$VENV/bin/python" -c "import lerobot, torch, av; from lerobot.datasets.lerobot_dataset import LeRobotDataset" >&2

printf '%s' "$STAMP_CONTENT" > "$STAMP.tmp"
mv "$STAMP.tmp" "$STAMP"
echo "$VENV/bin/python"
