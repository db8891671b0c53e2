"""Tuned against paper gains on the same held-out noise: the table and figures.

Small sizes by default (64 paths of 5 s, a minute or two eagerly); the shipped result's full
check is 3,000 paths of 30 s:

    python examples/compare_gains.py
    python examples/compare_gains.py --paths 3000 --horizon 30 --out runs/compare-full

Writes OUT/trajectories.png (a few paths of each gain set against ±kc_i, same noise) and, if
the tuned file has a tuning history, OUT/history.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import torch

import cfc_torch
from tuning.plots import plot_history, plot_trajectories
from tuning.report import comparison_table
from tuning.seeds import seed_for
from tuning.verify import VerificationSettings, verify_population

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"


def _load(path: Path) -> tuple[cfc_torch.Gains, dict]:
    import json

    text = path.read_text(encoding="utf-8")
    return cfc_torch.Gains.from_json(text), json.loads(text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tuned", type=Path, default=RESULTS / "paper_example_1_tuned.json")
    p.add_argument("--paper", type=Path, default=RESULTS / "paper_gains_example_1.json")
    p.add_argument("--preset", default="paper-example-1", choices=sorted(cfc_torch.presets.PRESETS))
    p.add_argument("--paths", type=int, default=64, help="held-out paths per gain set")
    p.add_argument("--horizon", type=float, default=5.0, help="seconds (the paper's horizon is 30)")
    p.add_argument("--batch", type=int, default=1000)
    p.add_argument("--seed", type=int, default=1, help="run seed; held-out noise seeds derive from it")
    p.add_argument("--plot-paths", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("runs") / "compare")
    p.add_argument("--no-plots", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    if not args.tuned.is_file():
        print(f"error: {args.tuned} does not exist; make it with cfc-tune (see its 'command' key) or pass --tuned",
              file=sys.stderr)
        return 2
    tuned, meta = _load(args.tuned)
    paper, _ = _load(args.paper)
    sc = dataclasses.replace(cfc_torch.presets.PRESETS[args.preset](), t_final=args.horizon)
    vs = VerificationSettings(paths=args.paths, batch=min(args.batch, args.paths), seed=args.seed)
    reports = verify_population(sc, [tuned, paper], vs)
    print(comparison_table({"tuned": reports[0], "paper": reports[1]}))
    if meta.get("command"):
        print(f"\ntuned gains made by: {meta['command']}")
    if not args.no_plots:
        args.out.mkdir(parents=True, exist_ok=True)
        plot_trajectories(sc, {"tuned": tuned, "paper": paper}, args.out / "trajectories.png",
                          paths=args.plot_paths, seed=seed_for(args.seed, "verify", 99_999))
        print(f"wrote {args.out / 'trajectories.png'}")
        if meta.get("history"):
            plot_history(meta["history"], args.out / "history.png")
            print(f"wrote {args.out / 'history.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
