"""How far a float32 rollout's worst constraint ratio lies from float64's, path by path, on the same noise.

Held-out verification screens paths in float32 and re-runs in float64 exactly the paths whose
float32 worst ratio W = max_i max_t max(|x_i|/kc_i, |ξ_i|/kb_i) lies within a margin δ of 1, or
that failed (tuning.screen). This measures |W32 − W64| over many paths and designs (those that
fail in neither dtype), the paths whose violation flags differ, the share of paths each δ re-runs
and the count errors a screen with that δ would make, and prints the margin's safety factor: δ
over the largest discrepancy seen.

    python benchmarks/screening_margin.py --paths 2000 --json benchmarks/results/screening_margin.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import warnings
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

import cfc_torch as C  # noqa: E402
from tuning.screen import SCREEN_MARGIN, flagged_paths, worst_ratio  # noqa: E402


def designs() -> dict[str, tuple[C.Scenario, C.Gains]]:
    ex1, ex2 = C.presets.paper_example_1(), C.presets.paper_example_2(kc3_offset=4.5)
    res = ROOT / "examples" / "results"
    out = {"ex1 paper gains": (ex1, ex1.paper_gains)}
    for name, file in (("ex1 tuned (paper structure)", "paper_example_1_tuned.json"),
                       ("ex1 integral-action tuned", "paper_example_1_integral_tuned.json")):
        if (res / file).exists():
            d = C.load_design((res / file).read_text())
            out[name] = (d.scenario(ex1), d.gains)
    tuned = C.load_design((res / "paper_example_1_tuned.json").read_text()).gains
    c = tuned.c.clone()
    c[0] *= 1.6
    out["ex1 tuned, c_1 x 1.6"] = (ex1, dataclasses.replace(tuned, c=c))
    out["ex2 amended, paper gains (barrier crossings)"] = (ex2, ex2.paper_gains)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=7_000_000)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows, all_gaps = {}, []
    for name, (sc, g) in designs().items():
        t0 = time.perf_counter()
        kw = dict(n_paths=args.paths, seed=args.seed, record_every=None, compile=True)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", C.ScenarioWarning)
            r64 = C.simulate(sc, g, dtype=torch.float64, **kw)
            r32 = C.simulate(sc, g, dtype=torch.float32, **kw)
        w64, w32 = worst_ratio(r64), worst_ratio(r32)
        flag64 = r64.failed | r64.violated
        flag32 = r32.failed | r32.violated
        both_clear = ~r64.failed & ~r32.failed & torch.isfinite(w64) & torch.isfinite(w32)
        gap = (w32 - w64).abs()[both_clear]
        near = (w32 - w64).abs()[both_clear & ((w64 - 1).abs() < 0.3)]  # where a count could turn
        all_gaps.append(gap)
        margins = (1e-2, 0.02, 0.05, 0.1, 0.15, 0.2)
        share = {f"{d:g}": len(flagged_paths(r32, d)) / args.paths for d in margins}
        missed = {}
        for d in margins:
            rerun = torch.zeros(args.paths, dtype=torch.bool)
            rerun[flagged_paths(r32, d)] = True
            missed[f"{d:g}"] = int(((r64.violated != r32.violated) & ~rerun).sum())
        rows[name] = {
            "paths": args.paths, "violating_f64": int(r64.violated.sum()), "violating_f32": int(r32.violated.sum()),
            "failed_f64": int(r64.failed.sum()), "failed_f32": int(r32.failed.sum()),
            "flag_disagreements": int((flag64 != flag32).sum()),
            "gap_max": float(gap.max()) if gap.numel() else 0.0,
            "gap_q999": float(gap.quantile(0.999)) if gap.numel() else 0.0,
            "gap_median": float(gap.median()) if gap.numel() else 0.0,
            "gap_max_near_1": float(near.max()) if near.numel() else 0.0, "paths_near_1": int(near.numel()),
            "rerun_share_by_margin": share,
            "count_errors_by_margin": missed,
            "seconds": time.perf_counter() - t0,
        }
        r = rows[name]
        print(f"{name:46s} viol f64/f32 {r['violating_f64']}/{r['violating_f32']}  failed {r['failed_f64']}/"
              f"{r['failed_f32']}  |W32-W64| median {r['gap_median']:.2e} q99.9 {r['gap_q999']:.2e} max "
              f"{r['gap_max']:.2e} (|W64 - 1| < 0.3: {r['gap_max_near_1']:.2e} on {r['paths_near_1']})  re-run share at δ={SCREEN_MARGIN:g}: "
              f"{len(flagged_paths(r32, SCREEN_MARGIN)) / args.paths:.4f}", flush=True)
    gap = torch.cat(all_gaps)
    summary = {"margin": SCREEN_MARGIN, "gap_max_all": float(gap.max()), "paths_compared": int(gap.numel()),
               "safety_factor": SCREEN_MARGIN / max(float(gap.max()), 1e-300)}
    print(f"largest |W32 - W64| on {summary['paths_compared']} unflagged paths: {summary['gap_max_all']:.3e}; "
          f"margin δ = {SCREEN_MARGIN:g} is {summary['safety_factor']:.0f}x that")
    payload = {"command": "python benchmarks/screening_margin.py " + " ".join(argv or sys.argv[1:]),
               "designs": rows, "summary": summary, "torch": torch.__version__}
    if args.json:
        args.json.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    return payload


if __name__ == "__main__":
    main()
