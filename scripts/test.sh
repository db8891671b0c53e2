#!/usr/bin/env bash
# The README's test command: set-up (idempotent), then the fast suite on every core
# (pytest-xdist; PYTEST_WORKERS=1 runs it in one process). Slow tests: -m slow.
# --dist loadgroup: tests marked with one xdist_group run in one worker (the compiled-forward
# tests of tests/test_fast_path.py share their graph); the others are spread as they come.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
workers=${PYTEST_WORKERS:-auto}
if [ "$workers" = 1 ]; then
  python3 -m pytest -q "$@"
else
  python3 -m pytest -q -n "$workers" --dist loadgroup "$@"
fi
