#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment in .venv and install omgs with the given extras.
# Usage: scripts/bootstrap.sh EXTRAS   e.g. scripts/bootstrap.sh server,dev
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-server}"
py="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$py" -m venv .venv
fi
stamp=".venv/.omgs-installed-${extras//,/-}"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  # torch first, pinned: the CPU build that pip finds locally on CPU machines (no torchvision anywhere).
  .venv/bin/python -m pip install -q "torch==2.13.0"
  .venv/bin/python -m pip install -q -e ".[${extras}]"
  touch "$stamp"
fi
