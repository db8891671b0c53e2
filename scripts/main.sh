#!/usr/bin/env bash
# The README's main job: set-up (idempotent), then autotune paper example 1 and print the
# table of tuned against paper gains (and a 100-candidate random search on the same budget)
# on the same held-out noise, and write the trajectories figure (tuned against paper gains on
# the same noise, between the bounds ±kc_i(t)) and the cost history. Extra args go to cfc-tune
# (e.g. --resume after a Ctrl-C). Results: runs/paper-example-1/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
OUT=${OUT:-runs/paper-example-1}
args=(--preset paper-example-1 --random-search 100 --verify-paths 12000 --out "$OUT")
args+=(--plots)
if [ -e "$OUT/checkpoint.pt" ] && [[ " $* " != *" --resume "* ]]; then args+=(--resume); fi
mkdir -p "$OUT"
stamp="$(mktemp "$OUT/.started.XXXXXX")"  # tells this run's figure from an older one
trap 'rm -f "$stamp"' EXIT
status=0
cfc-tune "${args[@]}" "$@" || status=$?
if [ "$OUT/trajectories.png" -nt "$stamp" ]; then
  echo "trajectories figure: $OUT/trajectories.png"
fi
exit "$status"
