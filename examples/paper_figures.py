"""The paper's figures 2-7 (section V.A) for the paper gains and a second design, on the same noise.

Each figure shows, for both designs on one axis, the median over paths, the 5-95 % band and
one sample path (the same noise for both), with the bounds:
fig2_x1.png (x_1 against x_d, ±kc_1, and e = x_1 - x_d), fig3_x2.png and fig4_x3.png (x_2, x_3
against ±kc_i), fig5_theta.png (θ̂_i), fig6_r.png (r_i), fig7_u_v.png (v with the dead-zone
thresholds, and u). The second design defaults to the shipped tuned gains of example 1
(examples/results/paper_example_1_tail_level_2e-4.json, the main job's design at check level
2e-4, which docs/paper_comparison.md measures); --gains picks another file. The noise is
held out (seeds of the "verify" role, batch indices from 90,000, never used for tuning).

    python examples/paper_figures.py --out docs/figures              # 1,000 paths of 30 s (a few minutes)
    python examples/paper_figures.py --paths 8 --horizon 2 --no-compile --out runs/figures-tiny

Also writes OUT/figures.json: the paths, seeds and per-design metrics behind the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

import cfc_torch
from tuning.job import load_gains_file
from tuning.io import write_json
from tuning.plots import plot_paper_figures
from tuning.seeds import seed_for

HERE = Path(__file__).resolve().parent
TUNED = HERE / "results" / "paper_example_1_tail_level_2e-4.json"  # the design docs/paper_comparison.md measures
SEED_INDEX = 90_000  # figure batches use seed_for(seed, "verify", 90_000 + j): held out, apart from verification's


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper-example-1", choices=sorted(cfc_torch.presets.PRESETS))
    p.add_argument("--gains", type=Path, default=TUNED, help="the second design (a gains JSON file)")
    p.add_argument("--label", default="tuned", help="its label in the figures (default 'tuned')")
    p.add_argument("--paths", type=int, default=1000, help="paths per design (default 1000)")
    p.add_argument("--batch", type=int, default=250, help="paths per simulate call (default 250)")
    p.add_argument("--horizon", type=float, default=None, help="seconds (default: the scenario's, 30)")
    p.add_argument("--record-every", type=int, default=20, help="keep every m-th step (default 20: 50 Hz)")
    p.add_argument("--seed", type=int, default=0, help="run seed; the noise seeds derive from it")
    p.add_argument("--sample", type=int, default=0, help="index of the sample path (default 0)")
    p.add_argument("--out", type=Path, default=Path("runs") / "paper-figures")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                   help="simulate's fused path (default; --no-compile for tiny runs)")
    return p


def _check(args: argparse.Namespace) -> str | None:
    """The message of the first bad argument, or None."""
    if not args.gains.is_file():
        return f"--gains {args.gains} does not exist; give a gains JSON file (e.g. a cfc-tune gains.json)"
    for name in ("paths", "batch", "record_every"):
        if getattr(args, name) < 1:
            return f"--{name.replace('_', '-')} {getattr(args, name)}; give an int >= 1"
    if not 0 <= args.sample < args.paths:
        return f"--sample {args.sample}; give a path index in [0, --paths = {args.paths})"
    if args.horizon is not None and not args.horizon > 0:
        return f"--horizon {args.horizon}; give seconds > 0"
    return None


def record(scenario: cfc_torch.Scenario, designs: list[cfc_torch.Gains], *, paths: int, batch: int, seed: int,
           record_every: int, compile: bool) -> tuple[np.ndarray, dict[str, np.ndarray], list[dict], list[int]]:
    """Trajectories of every design on the same noise, batch by batch.

    Returns:
        t (T',), the arrays of `tuning.plots.plot_paper_figures` (float32; D designs, M = paths;
        NaN after a path's failure, where its state is frozen),
        the metrics of each design (Result.metrics over all paths) and the noise seeds.
    """
    pop = cfc_torch.Gains.stack(designs, kb_default=scenario.kb)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("x", "theta", "r", "u", "v", "xd")}
    summaries: dict[str, list[torch.Tensor]] = {k: [] for k in ("violated", "failed", "int_e2_late", "int_u2")}
    seeds, t = [], None
    for j in range((paths + batch - 1) // batch):
        m = min(batch, paths - j * batch)
        seeds.append(seed_for(seed, "verify", SEED_INDEX + j))
        with torch.no_grad():
            res = cfc_torch.simulate(scenario, pop, n_paths=m, seed=seeds[-1], record_every=record_every,
                                     compile=compile)
        t = res.t.numpy()
        gone = res.t[:, None, None] > res.t_failed[None]  # (T', D, M): a failed path is frozen, not drawn after
        for k in ("x", "theta", "r", "u", "v"):
            val = getattr(res, k)
            mask = gone if val.dim() == 3 else gone[..., None]
            parts[k].append(torch.where(mask, torch.nan, val).to(torch.float32).numpy())
        parts["xd"].append(res.w[..., 0].to(torch.float32).numpy())
        for k, acc in summaries.items():
            acc.append(getattr(res, k))
    traj = {k: np.concatenate(v, axis=2) for k, v in parts.items()}
    joined = {k: torch.cat(v, dim=-1) for k, v in summaries.items()}
    Tl = res.late_duration
    T = res.steps * res.dt
    metrics = []
    for d in range(len(designs)):
        ok = ~joined["failed"][d]
        k = int(joined["violated"][d].sum())
        metrics.append({
            "paths": paths, "violations": k, "violation_upper": cfc_torch.clopper_pearson_upper(k, paths),
            "failed": int((~ok).sum()),
            "rms_e_late": float((joined["int_e2_late"][d][ok].mean() / Tl).sqrt()) if ok.any() else None,
            "rms_u": float((joined["int_u2"][d][ok].mean() / T).sqrt()) if ok.any() else None,
        })
    return t, traj, metrics, seeds


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    torch.set_num_threads(1)
    bad = _check(args)
    if bad is None:
        try:
            sc = cfc_torch.presets.PRESETS[args.preset]()
            second = load_gains_file(args.gains, sc.n).gains
            if args.horizon is not None:
                sc = dataclasses.replace(sc, t_final=args.horizon)
            if sc.paper_gains is None:
                bad = f"--preset {args.preset} has no paper gains"
            second.broadcast(sc.n, dtype=torch.float64, device="cpu")
        except ValueError as exc:
            bad = str(exc)
    if bad is not None:
        print(f"error: {bad}", file=sys.stderr)
        return 2
    labels = ["paper", args.label]
    t0 = time.perf_counter()
    t, traj, metrics, seeds = record(sc, [sc.paper_gains, second], paths=args.paths, batch=min(args.batch, args.paths),
                                     seed=args.seed, record_every=args.record_every, compile=args.compile)
    kc = sc.kc.value(torch.as_tensor(t, dtype=torch.float64)).numpy()
    title = f"{sc.name}, {args.paths} paths of {sc.t_final:g} s, same noise for both designs\n"
    files = plot_paper_figures(t, traj, labels, kc, args.out, dead_zone=(sc.dead_zone.c_l, sc.dead_zone.c_r),
                               sample=args.sample, title=title)
    for name, m in zip(labels, metrics, strict=True):
        print(f"{name:>8}: rms_e_late {m['rms_e_late']:.4g}, rms u {m['rms_u']:.4g}, "
              f"{m['violations']} of {m['paths']} paths violate (95% upper bound {m['violation_upper']:.3g})")
    write_json(args.out / "figures.json", {
        "scenario": sc.name, "designs": dict(zip(labels, [sc.paper_gains.to_dict(), second.to_dict()], strict=True)),
        "gains_file": str(args.gains), "paths": args.paths, "t_final": sc.t_final, "dt": sc.dt,
        "record_every": args.record_every, "seeds": seeds, "sample_path": args.sample,
        "metrics": dict(zip(labels, metrics, strict=True)), "figures": [Path(f).name for f in files],
        "command": " ".join(["python", "examples/paper_figures.py", *(argv if argv is not None else sys.argv[1:])]),
        "wall_s": round(time.perf_counter() - t0, 1),
    })
    print("wrote " + ", ".join(files) + f", {args.out / 'figures.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
