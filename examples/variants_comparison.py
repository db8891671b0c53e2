"""The tracking error of the paper's structure and of the controller variants on paper example 1, on the same noise.

Draws e = x_1 - x_d (median over paths and the 5-95 % band) for the paper's gains, the shipped
tuned design of the paper's structure and the shipped tuned design of each controller variant
(examples/results/paper_example_1_<variant>_tuned.json), one population per controller
structure, every one on the same held-out noise, and writes the per-design metrics beside the
figure. The first panel holds the paper's gains, the tuned paper structure and the best
variant (lowest rms_e_late among those verified), the second every variant.

    python examples/variants_comparison.py --out docs/figures          # 1,000 paths of 30 s, a few minutes
    python examples/variants_comparison.py --paths 8 --horizon 2 --no-compile --out runs/variants-tiny
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import cfc_torch as C
from tuning.io import write_json
from tuning.plots import plot_comparison_errors
from tuning.seeds import seed_for

RES = Path(__file__).resolve().parent / "results"
SEED_INDEX = 91_000  # seed_for(seed, "verify", 91_000): held out, apart from every verification's batches
VARIANT_FILES = {"integral action": "paper_example_1_integral_tuned.json",
                 "weight vector": "paper_example_1_weight_vector_tuned.json",
                 "disturbance observer": "paper_example_1_observer_tuned.json"}


def designs(sc: C.Scenario) -> dict[str, C.Design]:
    out = {"paper gains": C.Design(gains=sc.paper_gains),
           "tuned, paper structure": C.load_design((RES / "paper_example_1_tuned.json").read_text())}
    for name, file in VARIANT_FILES.items():
        if (RES / file).exists():
            out[f"tuned, {name}"] = C.load_design((RES / file).read_text())
    return out


def run(sc: C.Scenario, ds: dict[str, C.Design], *, paths: int, horizon: float | None, seed: int,
        record_every: int, compile: bool) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, dict]]:
    """(t, {name: e (T', M), NaN after a failure}, {name: metrics}), every design on the same noise."""
    groups: dict[object, list[str]] = {}
    for name, d in ds.items():
        groups.setdefault(d.variant, []).append(name)
    errors, metrics, t = {}, {}, None
    for names in groups.values():
        pop = C.Gains.stack([ds[n].gains for n in names], kb_default=sc.kb)
        with torch.no_grad():
            res = C.simulate(ds[names[0]].scenario(sc), pop, t_final=horizon, n_paths=paths, seed=seed,
                             record_every=record_every, compile=compile)
        t = res.t.double().numpy()
        e = (res.x[..., 0] - res.w[..., 0]).double()  # (T', P, M)
        alive = t[:, None, None] < res.t_failed.double().numpy()[None]
        e = np.where(alive, e.numpy(), np.nan)
        for p, name in enumerate(names):
            errors[name] = e[:, p]
            m = res.metrics_per_candidate()[p]
            metrics[name] = {k: m[k] for k in ("rms_e_late", "mean_e_late", "sd_e_late", "violations", "paths",
                                               "rms_u", "max_abs_e")}
            metrics[name]["controller"] = "paper" if ds[name].variant is None else ds[name].variant.name
    return t, errors, metrics


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paths", type=int, default=1000)
    ap.add_argument("--horizon", type=float, default=None, help="seconds (default: the scenario's, 30)")
    ap.add_argument("--record-every", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="run seed; the noise seed derives from it")
    ap.add_argument("--out", type=Path, default=Path("runs") / "variants")
    ap.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    sc = C.presets.paper_example_1()
    ds = designs(sc)
    seed = seed_for(args.seed, "verify", SEED_INDEX)
    t0 = time.perf_counter()
    t, errors, metrics = run(sc, ds, paths=args.paths, horizon=args.horizon, seed=seed,
                             record_every=args.record_every, compile=args.compile)
    verified_variants = [n for n in ds if ds[n].variant is not None and
                         json.loads((RES / VARIANT_FILES[n.removeprefix("tuned, ")]).read_text())["verified"]]
    best = min(verified_variants, key=lambda n: metrics[n]["rms_e_late"], default=None)
    first = {k: errors[k] for k in ("paper gains", "tuned, paper structure", best) if k is not None}
    panels = {"the paper's gains, the tuned paper structure and the best variant": first,
              "the tuned controller variants": {k: v for k, v in errors.items() if ds[k].variant is not None}}
    args.out.mkdir(parents=True, exist_ok=True)
    plot_comparison_errors(t, {k: v for k, v in panels.items() if v}, args.out / "variants_e.png",
                           title=f"paper example 1: e over {args.paths} held-out paths (median, 5-95 %), same noise")
    write_json(args.out / "variants.json", {"command": "python examples/variants_comparison.py " + " ".join(
        argv if argv is not None else sys.argv[1:]), "seed": seed, "paths": args.paths, "best_variant": best,
        "metrics": metrics, "wall_s": time.perf_counter() - t0})
    for name, m in metrics.items():
        print(f"{name:36s} rms_e_late {m['rms_e_late']:.4f} mean {m['mean_e_late']:+.4f} sd {m['sd_e_late']:.4f} "
              f"violating {m['violations']}/{m['paths']}")
    print(f"wrote {args.out / 'variants_e.png'}, {args.out / 'variants.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
