#!/usr/bin/env bash
# One 30 s gradient case, run alternately with an earlier commit and with the working tree,
# on the same machine at the same time (the VM's speed drifts by up to 1.6x between runs, so
# only side-by-side figures compare). Prints each run and the ratio of the medians. A commit
# without the spare state store (before 2efa097) pays a fresh store in every gradient, as in its
# tuner; the working tree reports its second gradient in a row (the spare reused).
#
#   bash benchmarks/compare_commits.sh REV [PATHS] [HORIZON_S] [DTYPE] [REPEATS] [SEGMENT]
#   e.g. bash benchmarks/compare_commits.sh d29a031 256 30.0 float64 2
#   SEGMENT: steps between stored states (default auto; e.g. 100 for the recomputing backward).
set -euo pipefail
cd "$(dirname "$0")/.."
REV=${1:?give a commit, e.g. HEAD~1}
M=${2:-256}; T=${3:-30.0}; DTYPE=${4:-float64}; REPEATS=${5:-2}; SEG=${6:-auto}
OLD=$(mktemp -d)/old
trap 'git worktree remove --force "$OLD" >/dev/null 2>&1 || true' EXIT
git worktree add -q --detach "$OLD" "$REV"
run() {  # $1: tree; prints the gradient seconds (the second of two in a row for the new bench)
  (cd "$1" && PYTHONPATH="$1" OMP_NUM_THREADS=1 python benchmarks/bench.py --grad-case "$M" "$T" "$DTYPE" compiled "$SEG" \
     --threads 1 2>/dev/null | grep '^{' | python -c 'import json, sys; print(json.loads(sys.stdin.read())["gradient_s"])')
}
old=(); new=()
for _ in $(seq "$REPEATS"); do
  o=$(run "$OLD"); n=$(run "$PWD"); old+=("$o"); new+=("$n")
  echo "gradient $M paths, $T s, $DTYPE, segment $SEG: $REV ${o} s | working tree ${n} s"
done
python - "${old[*]}" "${new[*]}" <<'EOF'
import statistics, sys
o, n = (statistics.median(map(float, a.split())) for a in sys.argv[1:3])
print(f"median: {o:.2f} s -> {n:.2f} s ({o / n:.2f}x)")
EOF
