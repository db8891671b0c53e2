#!/usr/bin/env bash
# The README's test command: set-up (idempotent), then the fast suite (slow tests: -m slow).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
python3 -m pytest -q "$@"
