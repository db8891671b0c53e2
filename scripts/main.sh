#!/usr/bin/env bash
# The README's main job: set-up (idempotent), then autotune paper example 1 (the gains c_i, the
# filter gain ζ and the barrier bounds kb) and print the table of tuned against paper gains (and
# the start, and the shipped integral-action variant as a reference column) on the same held-out
# noise, and write the trajectories figure (tuned against paper gains on the same noise, between
# the bounds ±kc_i(t)) and the cost history.
# Results: runs/paper-example-1/. Extra args go to cfc-tune.
# `--resume auto` continues the run in $OUT after a Ctrl-C or a kill when its checkpoint is of
# this same job, starts afresh where there is none, and refuses (exit 2, naming what differs)
# a checkpoint of another job, e.g. one made with other settings: pick another OUT=... then.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
OUT=${OUT:-runs/paper-example-1}
args=(--preset paper-example-1 --tune c,zeta,kb --box kb=0.1,4 --lr 0.4 --frontier-checks 3 --verify-paths 12000 --out "$OUT")
args+=(--reference "integral action=examples/results/paper_example_1_integral_tuned.json")
mkdir -p "$OUT"
stamp="$(mktemp "$OUT/.started.XXXXXX")"  # tells this run's figure from an older one
trap 'rm -f "$stamp"' EXIT
status=0
cfc-tune "${args[@]}" --resume auto "$@" || status=$?
if [ "$OUT/trajectories.png" -nt "$stamp" ]; then
  echo "trajectories figure: $OUT/trajectories.png"
fi
exit "$status"
