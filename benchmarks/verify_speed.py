"""Held-out verification wall time, side by side: float64 against float32 screening, one against two threads.

Runs `cfc-verify` on one design (default: the shipped tuned design of paper example 1) with each
configuration in turn, alternating the order over --repeats rounds, on the same held-out noise,
and prints the wall times, their ratio to the first configuration and the counts (which must be
identical). Every run is a fresh process with the compiled kernels already in the on-disk cache
(one warm-up run first), so the times are verification, not compilation.

    python benchmarks/verify_speed.py --paths 12000 --json benchmarks/results/verify_speed.json   # ~15 min

Configurations (cfc-verify flags):
  exact f64, 1 thread, batch 1000        --precision exact --threads 1 --batch 1000   (the reference)
  screened, 1 thread, batch 1000         --threads 1 --batch 1000
  screened, 1 thread, batch 4000         --threads 1 --batch 4000
  screened, 2 threads, batch 4000        --threads 2 --batch 4000
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {
    "exact f64, 1 thread, batch 1000": ["--precision", "exact", "--threads", "1", "--batch", "1000"],
    "screened, 1 thread, batch 1000": ["--threads", "1", "--batch", "1000"],
    "screened, 1 thread, batch 4000": ["--threads", "1", "--batch", "4000"],
    "screened, 2 threads, batch 4000": ["--threads", "2", "--batch", "4000"],
}


def run(gains: Path, paths: int, seed: int, flags: list[str]) -> tuple[float, str]:
    cmd = ["cfc-verify", str(gains), "--preset", "paper-example-1", "--paths", str(paths), "--seed", str(seed),
           "--no-progress", *flags]
    env = {**os.environ, "OMP_NUM_THREADS": flags[flags.index("--threads") + 1]}
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    if out.returncode not in (0, 3):
        raise SystemExit(f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stderr[-2000:]}")
    m = re.search(r"(\d+) of (\d+) paths violate", out.stdout)
    return wall, m.group(0) if m else out.stdout.strip().splitlines()[-1]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", type=Path, default=ROOT / "examples" / "results" / "paper_example_1_tuned.json")
    ap.add_argument("--paths", type=int, default=12000)
    ap.add_argument("--seed", type=int, default=11, help="run seed of the held-out noise")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    for flags in CONFIGS.values():  # warm the on-disk kernel cache for every configuration
        run(args.gains, 16, args.seed, flags)
    walls: dict[str, list[float]] = {k: [] for k in CONFIGS}
    counts: dict[str, str] = {}
    for r in range(args.repeats):
        order = list(CONFIGS) if r % 2 == 0 else list(reversed(CONFIGS))
        for name in order:
            wall, count = run(args.gains, args.paths, args.seed, CONFIGS[name])
            walls[name].append(wall)
            counts[name] = count
            print(f"  {name:34s} {wall:7.1f} s  {count}", flush=True)
    ref = min(walls[next(iter(CONFIGS))])
    rows = {k: {"wall_s": min(v), "speedup": ref / min(v), "counts": counts[k]} for k, v in walls.items()}
    print(f"\n{args.paths} paths of 30 s, {args.gains.name}, seed {args.seed} (best of {args.repeats}):")
    for name, row in rows.items():
        print(f"  {name:34s} {row['wall_s']:7.1f} s  x{row['speedup']:.2f}  {row['counts']}")
    same = len({r["counts"] for r in rows.values()}) == 1
    print("counts identical" if same else "COUNTS DIFFER")
    payload = {"command": "python benchmarks/verify_speed.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               "paths": args.paths, "seed": args.seed, "gains": str(args.gains.relative_to(ROOT)), "rows": rows,
               "counts_identical": same, "cpus": os.cpu_count()}
    if args.json:
        args.json.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    return payload


if __name__ == "__main__":
    main()
