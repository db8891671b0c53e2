"""Peak memory of held-out verification against the number of paths (it should not grow with them).

    python benchmarks/verify_memory.py                        # 1,000 / 10,000 / 100,000 paths, 0.5 s
    python benchmarks/verify_memory.py --paths 1000 100000 --horizon 1.0 --no-compile

Each count runs in a fresh process (so one run's peak cannot hide another's): paper example 1,
its paper gains, `tuning.verify` with batches of --batch paths (the CLI's default 1,000), the
compiled path unless --no-compile. After one warm-up batch (imports, compiled graphs, one
batch's buffers) the child records its resident set size, verifies, and records it again: the
peak (getrusage's ru_maxrss) and, since a peak set while compiling could hide later growth,
the current size (VmRSS of /proc/self/status, Linux). The table gives both and the growth of
the peak per 1,000 paths.
Verification keeps one float per path (its worst ratio, for the tail estimate) and nothing
else that grows: 0.8 MB at 100,000 paths.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _peak_mib() -> float:
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux (bytes on macOS)
    return kib / 1024.0 if sys.platform != "darwin" else kib / 2**20


def _current_mib() -> float | None:
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def child(paths: int, horizon: float, batch: int, compile_: bool) -> dict:
    import dataclasses

    import torch

    import cfc_torch
    from tuning.verify import VerificationSettings, verify

    torch.set_num_threads(1)
    sc = dataclasses.replace(cfc_torch.presets.paper_example_1(), t_final=horizon)
    settings = VerificationSettings(paths=paths, batch=batch, t_final=horizon, compile=compile_)
    # one batch first, so the "before" figure holds the imports, the compiled graphs and one batch's buffers
    verify(sc, sc.paper_gains, dataclasses.replace(settings, paths=batch))
    before, now_before = _peak_mib(), _current_mib()
    t0 = time.perf_counter()
    rep = verify(sc, sc.paper_gains, settings)
    return {"paths": rep.paths, "violations": rep.violations, "engine": rep.engine, "wall_s": time.perf_counter() - t0,
            "peak_before_mib": before, "peak_after_mib": _peak_mib(), "rss_before_mib": now_before,
            "rss_after_mib": _current_mib()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--paths", type=int, nargs="+", default=[1_000, 10_000, 100_000])
    p.add_argument("--horizon", type=float, default=0.5, help="seconds per path (default 0.5)")
    p.add_argument("--batch", type=int, default=1000, help="paths per simulate call (default 1000)")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, args.horizon, args.batch, args.compile)))
        return
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    rows = []
    print(f"verification of paper example 1, {args.horizon:g} s paths, batches of {args.batch}, "
          f"{'compiled' if args.compile else 'eager'}, one process per row")
    print(f"{'paths':>9} {'peak RSS before':>16} {'peak RSS after':>15} {'growth':>8} {'RSS before':>11} "
          f"{'RSS after':>11} {'wall':>8}  engine")
    for n in args.paths:
        cmd = [sys.executable, __file__, "--child", str(n), "--horizon", str(args.horizon), "--batch", str(args.batch),
               "--compile" if args.compile else "--no-compile"]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
        row = json.loads(out.strip().splitlines()[-1])
        rows.append(row)
        growth = row["peak_after_mib"] - row["peak_before_mib"]
        now = "".join(f" {v:>7.0f} MiB" if v is not None else f" {'-':>11}"
                      for v in (row["rss_before_mib"], row["rss_after_mib"]))
        print(f"{row['paths']:>9,} {row['peak_before_mib']:>12.0f} MiB {row['peak_after_mib']:>11.0f} MiB "
              f"{growth:>4.0f} MiB{now} {row['wall_s']:>7.1f}s  {row['engine']}", flush=True)
    if len(rows) > 1:
        a, b = rows[0], rows[-1]
        per_k = (b["peak_after_mib"] - a["peak_after_mib"]) / ((b["paths"] - a["paths"]) / 1000)
        print(f"peak RSS from {a['paths']:,} to {b['paths']:,} paths: {a['peak_after_mib']:.0f} -> "
              f"{b['peak_after_mib']:.0f} MiB ({per_k:+.3f} MiB per 1,000 paths)")


if __name__ == "__main__":
    main()
