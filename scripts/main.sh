#!/usr/bin/env bash
# The README's main job: set-up (idempotent), then autotune paper example 1 and print the
# table of tuned against paper gains (and a 100-candidate random search on the same budget)
# on the same held-out noise. Extra args go to cfc-tune
# (e.g. --resume after a Ctrl-C). Results: runs/paper-example-1/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
OUT=${OUT:-runs/paper-example-1}
args=(--preset paper-example-1 --random-search 100 --verify-paths 12000 --out "$OUT")
if [ -e "$OUT/checkpoint.pt" ] && [[ " $* " != *" --resume "* ]]; then args+=(--resume); fi
exec cfc-tune "${args[@]}" "$@"
