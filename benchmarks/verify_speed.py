"""Held-out verification wall time, side by side: float64 against float32 screening, one batch
per simulate call against several, one thread against two.

Runs `cfc-verify` on one design (default: the shipped tuned design of paper example 1) with each
configuration in turn, alternating the order over --repeats rounds, on the same held-out noise
(batches of 1,000 paths, batch j on its own seed), and prints the wall times, their ratio to the
first configuration, the counts (which must be identical) and whether the screened reports agree
entry by entry (counts, bounds, metrics, worst ratios: they must, batches per call and threads
being execution only). Every run is a fresh process with the compiled kernels already in the
on-disk cache (a warm-up run of one call per configuration first, at that configuration's call
size), so the times are verification, not compilation.

    python benchmarks/verify_speed.py --paths 12000 --json benchmarks/results/verify_speed.json   # ~15 min

Configurations (cfc-verify flags):
  exact f64, 1 thread, 1 batch per call     --precision exact --threads 1 --batches-per-call 1   (the reference)
  screened, 1 thread, 1 batch per call      --threads 1 --batches-per-call 1
  screened, 1 thread, 4 batches per call    --threads 1 --batches-per-call 4
  screened, 2 threads, 4 batches per call   --threads 2 --batches-per-call 4
  screened, default threads, 4 per call     (cfc-verify's defaults: 1 thread on two cores, else the probe's choice)
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {
    "exact f64, 1 thread, 1 batch per call": ["--precision", "exact", "--threads", "1", "--batches-per-call", "1"],
    "screened, 1 thread, 1 batch per call": ["--threads", "1", "--batches-per-call", "1"],
    "screened, 1 thread, 4 batches per call": ["--threads", "1", "--batches-per-call", "4"],
    "screened, 2 threads, 4 batches per call": ["--threads", "2", "--batches-per-call", "4"],
    "screened, default threads, 4 per call": [],
}
BATCH = 1000


def per_call(flags: list[str]) -> int:
    """The batches per call of a configuration's flags (cfc-verify's default where not given)."""
    from tuning.job import COMMAND_BATCHES_PER_CALL

    return int(flags[flags.index("--batches-per-call") + 1]) if "--batches-per-call" in flags \
        else COMMAND_BATCHES_PER_CALL


#: Report entries that say how a run went rather than what it found.
EXECUTION = ("wall_s", "threads", "thread_probe", "precision", "float64_reruns")


def run(gains: Path, paths: int, seed: int, flags: list[str], tmp: Path) -> tuple[float, str, dict]:
    """(wall seconds, the count line, the design's report without its execution entries)."""
    out_json = tmp / "report.json"
    cmd = ["cfc-verify", str(gains), "--preset", "paper-example-1", "--paths", str(paths), "--seed", str(seed),
           "--batch", str(BATCH), "--no-progress", "--json", str(out_json), *flags]
    env = dict(os.environ)
    if "--threads" in flags:
        env["OMP_NUM_THREADS"] = flags[flags.index("--threads") + 1]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    if out.returncode not in (0, 3):
        raise SystemExit(f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stderr[-2000:]}")
    m = re.search(r"(\d+) of (\d+) paths violate", out.stdout)
    report = json.loads(out_json.read_text())["reports"]["gains"]
    return wall, m.group(0) if m else out.stdout.strip().splitlines()[-1], {
        k: v for k, v in report.items() if k not in EXECUTION}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", type=Path, default=ROOT / "examples" / "results" / "paper_example_1_tuned.json")
    ap.add_argument("--paths", type=int, default=12000)
    ap.add_argument("--seed", type=int, default=11, help="run seed of the held-out noise")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp())
    for flags in CONFIGS.values():  # warm the on-disk kernel cache: one call of each configuration's size
        run(args.gains, min(args.paths, BATCH * per_call(flags)), args.seed, flags, tmp)
    walls: dict[str, list[float]] = {k: [] for k in CONFIGS}
    counts: dict[str, str] = {}
    reports: dict[str, dict] = {}
    for r in range(args.repeats):
        order = list(CONFIGS) if r % 2 == 0 else list(reversed(CONFIGS))
        for name in order:
            wall, count, reports[name] = run(args.gains, args.paths, args.seed, CONFIGS[name], tmp)
            walls[name].append(wall)
            counts[name] = count
            print(f"  {name:42s} {wall:7.1f} s  {count}", flush=True)
    ref = min(walls[next(iter(CONFIGS))])
    rows = {k: {"wall_s": min(v), "speedup": ref / min(v), "counts": counts[k]} for k, v in walls.items()}
    print(f"\n{args.paths} paths of 30 s, {args.gains.name}, seed {args.seed} (best of {args.repeats}):")
    for name, row in rows.items():
        print(f"  {name:42s} {row['wall_s']:7.1f} s  x{row['speedup']:.2f}  {row['counts']}")
    same = len({r["counts"] for r in rows.values()}) == 1
    screened = [reports[k] for k in CONFIGS if k.startswith("screened")]
    agree = all(rep == screened[0] for rep in screened)
    print("counts identical" if same else "COUNTS DIFFER")
    print("screened reports identical entry by entry" if agree else "SCREENED REPORTS DIFFER")
    payload = {"command": "python benchmarks/verify_speed.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               "paths": args.paths, "seed": args.seed, "gains": str(args.gains.relative_to(ROOT)), "rows": rows,
               "counts_identical": same, "screened_reports_identical": agree, "cpus": os.cpu_count()}
    if args.json:
        args.json.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    return payload


if __name__ == "__main__":
    main()
