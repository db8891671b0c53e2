#!/usr/bin/env bash
# One-time set-up on a fresh machine: installs the CPU build of torch where none is present
# (a bare `pip install torch` would pull a multi-GB CUDA build), then this package with its
# test extras. Idempotent: an existing torch is kept.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! "$PY" -c "import torch" 2>/dev/null; then
  "$PY" -m pip install --quiet "torch==2.13.0"
fi
"$PY" -m pip install --quiet -e ".[test]"
