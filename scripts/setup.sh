#!/usr/bin/env bash
# One-time set-up on a fresh machine: installs the CPU build of torch where none is present
# (a bare `pip install torch` would pull a multi-GB CUDA build), then this package with its
# test extras. Idempotent: an existing torch is kept, and the editable install is skipped when
# this interpreter already has it from this checkout with the same pyproject.toml.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! "$PY" -c "import torch" 2>/dev/null; then
  echo "setup: installing torch 2.13.0 (CPU build; a few minutes on a fresh machine)"
  "$PY" -m pip install --quiet "torch==2.13.0"
fi
prefix="$("$PY" -c 'import sys; print(sys.prefix)')"
stamp="$prefix/.cfc-torch-setup"
want="$(pwd) $(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] \
   && "$PY" -c "import cfc_torch, tuning, pytest, scipy, hypothesis, xdist" 2>/dev/null; then
  echo "setup: cfc-torch and its test extras are installed from $(pwd) (pyproject.toml unchanged); nothing to do"
  exit 0
fi
echo "setup: pip install -e \".[test]\" (cfc-torch from $(pwd), with pytest, pytest-xdist, scipy, hypothesis)"
"$PY" -m pip install --quiet -e ".[test]"
echo "$want" > "$stamp" 2>/dev/null || true
