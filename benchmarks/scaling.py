"""Scaling of verification over torch.distributed ranks: the same job with 1, 2, ... processes.

    python benchmarks/scaling.py [--procs 1,2] [--paths 2000] [--horizon 10] [--batch 1000]
                                 [--repeats 3] [--gains FILE] [--no-compile]

Each measurement launches `torchrun --standalone --nproc_per_node=K` on this script's worker,
which verifies the gains (default: the shipped tuned gains of paper example 1) on paper
example 1 with one intra-op thread per process, exactly as `cfc-verify GAINS --preset
paper-example-1 --paths P --horizon T --batch B` does. The worker first compiles on a 50-step
run of the same batch shape (compiling costs 15-60 s per process and does not shrink with
more ranks; a long verification pays it once), then times the verification between two
barriers. The driver also times the whole command (start-up, rendezvous, compile, run).
The process counts alternate within each repeat, since the machine's speed drifts.

Prints, per process count, the verification wall time (median, min-max over the repeats),
the speed-up and efficiency (speed-up / K) of the medians against one process, the CPU time
of all ranks together (what distributing adds in work) and of the slowest rank, the "CPU
speed-up" (one process's CPU time over the slowest rank's: what the wall speed-up would be
if every process had a core to itself), and the whole command's median wall time; and checks
that every run counted the same violations and gave the same bound (the ranks must not
change the answer). On a machine shared with other jobs the wall times carry their load
(printed per run on stderr, with each run's figures).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_GAINS = ROOT / "examples" / "results" / "paper_example_1_tuned.json"


def _worker(a: argparse.Namespace) -> None:
    import torch

    torch.set_num_threads(1)
    import cfc_torch
    from tuning import distributed
    from tuning.job import load_gains_file
    from tuning.process import allow_recompiles
    from tuning.verify import VerificationSettings, verify_population

    distributed.setup()
    scenario = cfc_torch.presets.paper_example_1()
    gains = load_gains_file(Path(a.gains), scenario.n).gains
    vs = VerificationSettings(paths=a.paths, batch=a.batch, t_final=a.horizon, dt=scenario.dt, compile=a.compile,
                              seed=a.seed)
    allow_recompiles(a.compile)
    warm = VerificationSettings(paths=a.batch * distributed.world_size(), batch=a.batch, t_final=0.05,
                                dt=scenario.dt, compile=a.compile, seed=a.seed)
    verify_population(scenario, [gains], warm)  # compiles this batch shape on every rank
    distributed.barrier()
    t, cpu = time.perf_counter(), time.process_time()
    rep = verify_population(scenario, [gains], vs)[0]
    cpu = time.process_time() - cpu  # this process's threads (the noise prefetch included)
    distributed.barrier()
    wall = time.perf_counter() - t
    cpus = distributed.gather(cpu)
    if distributed.is_main():
        print("RESULT " + json.dumps({"wall": wall, "cpu": sum(cpus), "cpu_max": max(cpus), "violations": rep.violations,
                                      "paths": rep.paths, "upper": rep.upper, "engine": rep.engine}), flush=True)


def _run(k: int, a: argparse.Namespace) -> dict:
    args = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={k}",
            str(Path(__file__).resolve()), "--worker", "--paths", str(a.paths), "--horizon", str(a.horizon),
            "--batch", str(a.batch), "--gains", str(a.gains), "--seed", str(a.seed),
            "--compile" if a.compile else "--no-compile"]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    t = time.perf_counter()
    res = subprocess.run(args, env=env, capture_output=True, text=True, check=False, cwd=tempfile.gettempdir())
    total = time.perf_counter() - t
    if res.returncode != 0:
        sys.exit(f"{k} process(es) failed (exit {res.returncode}):\n{res.stderr[-3000:]}")
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("RESULT "))
    return {**json.loads(line[len("RESULT "):]), "total": total}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--procs", default="1,2", help="process counts, comma-separated (default 1,2)")
    ap.add_argument("--paths", type=int, default=2000)
    ap.add_argument("--horizon", type=float, default=10.0)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gains", type=Path, default=DEFAULT_GAINS)
    ap.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        _worker(a)
        return
    procs = [int(p) for p in a.procs.split(",")]
    if procs[0] != 1:
        ap.error(f"--procs {a.procs}: start with 1, the baseline of the speed-ups")
    runs: dict[int, list[dict]] = {k: [] for k in procs}
    for i in range(a.repeats):
        for k in procs if i % 2 == 0 else procs[::-1]:
            r = _run(k, a)
            runs[k].append(r)
            print(f"repeat {i + 1}: {k} process(es): verification {r['wall']:.2f} s (CPU {r['cpu']:.2f} s), "
                  f"command {r['total']:.1f} s, load {os.getloadavg()[0]:.1f}", file=sys.stderr, flush=True)
    answers = {(r["violations"], r["paths"], r["upper"]) for rs in runs.values() for r in rs}
    base = statistics.median(r["wall"] for r in runs[1])
    base_cpu = statistics.median(r["cpu"] for r in runs[1])
    steps = round(a.horizon / 1e-3)
    print(f"cfc-verify job: paper example 1, {a.paths} paths of {a.horizon:g} s in batches of {a.batch}, "
          f"{'compiled' if a.compile else 'eager'}, float64, 1 thread per process; {a.repeats} repeats")
    print(f"{'procs':>5}  {'verify s (median, min-max)':>28}  {'speed-up':>8}  {'efficiency':>10}  "
          f"{'M path-steps/s':>14}  {'CPU s: all ranks, slowest':>25}  {'CPU speed-up':>12}  {'command s':>9}")
    for k in procs:
        walls = [r["wall"] for r in runs[k]]
        med = statistics.median(walls)
        speed = base / med
        print(f"{k:>5}  {med:>12.2f} ({min(walls):>6.2f}-{max(walls):>6.2f})  {speed:>7.2f}x  {speed / k:>9.0%}  "
              f"{a.paths * steps / med / 1e6:>14.2f}  {statistics.median(r['cpu'] for r in runs[k]):>16.2f}, "
              f"{statistics.median(r['cpu_max'] for r in runs[k]):>7.2f}  "
              f"{base_cpu / statistics.median(r['cpu_max'] for r in runs[k]):>11.2f}x  "
              f"{statistics.median(r['total'] for r in runs[k]):>9.1f}")
    print("same answer on every run: " + ("yes" if len(answers) == 1 else f"NO: {sorted(answers)}")
          + f" ({runs[procs[0]][0]['violations']} of {a.paths} paths violate, engine {runs[procs[0]][0]['engine']})")


if __name__ == "__main__":
    main()
