"""The tracking/safety trade-off of example 1 over (c_1, ζ, kb_1, kb_2): what designs can reach at all.

    python examples/frontier.py                              # 16 designs x 2,000 paths of 30 s (~5 min, 1 core)
    python examples/frontier.py --kb2 1 --zeta 7,9,12        # the gains alone, the printed bounds
    python examples/frontier.py --paths 200 --horizon 5      # a quick look
    python examples/frontier.py --c1 1.8,2.0,2.2,2.4 --kb1 0.25,0.18 --kb2 1.8   # narrower kb_1

Every design is the paper's (a_i = 2, γ_i = 1, σ_i = 0.1) with c = [c_1, 2, 2], the filter gain
ζ (ζ_m tied to it, SPEC §3.5) and the barrier bounds kb_1(t) and kb_2(t) scaled by factors (offset
and amplitude together; kb_1 as printed by default, kb_3 as printed), run as one population on the same noise (seeds of
run seed --seed, role "verify": disjoint from every tuning seed of run seed 0). Prints, per
design, the violating paths, the 95% Clopper-Pearson bound, the estimated violation probability
(cfc_torch.tail_exceedance), the largest per-path worst ratios and rms_e_late. a_i, γ_i, σ_i
and c_3 barely move either column on this example (SPEC §7: ξ³/K is tiny; the -(1/4) ξ_3 K_3
term, gain ~kb_3⁴/4 ≈ 450, dominates c_3 z_3), so c_1 and ζ are where the gains' trade-off
lives; the barrier bounds are the designer's too (SPEC §9), and a wider kb_2 moves the
frontier, up to the sampled loop's edge (kb_2 x 1.83 keeps dt·kb_2⁴/4 <= 1.5, cfc_torch.barrier).
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import torch

import cfc_torch as C
from tuning.verify import VerificationSettings, verify_population


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--c1", default="2.0,2.4,2.8,3.2", help="comma-separated c_1 values")
    p.add_argument("--zeta", default="12", help="comma-separated ζ values")
    p.add_argument("--kb1", default="1", help="comma-separated scales of kb_1(t)")
    p.add_argument("--kb2", default="1,1.3,1.6,1.8", help="comma-separated scales of kb_2(t)")
    p.add_argument("--paths", type=int, default=2000)
    p.add_argument("--batch", type=int, default=1000)
    p.add_argument("--horizon", type=float, default=None, help="seconds (default: the scenario's 30 s)")
    p.add_argument("--seed", type=int, default=99, help="run seed whose 'verify' noise is used (default 99)")
    p.add_argument("--no-compile", action="store_true")
    p.add_argument("--json", type=Path, help="also write the rows here")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    sc = C.presets.paper_example_1()
    grid = list(itertools.product(*(tuple(float(v) for v in x.split(",")) for x in (a.c1, a.zeta, a.kb1, a.kb2))))
    base = C.BarrierBounds.from_signal(sc.kb)
    cands = [C.Gains(c=[c1, 2.0, 2.0], a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=z,
                     kb=base.scaled(torch.tensor([k1, k2, 1.0], dtype=torch.float64))) for c1, z, k1, k2 in grid]
    vs = VerificationSettings(paths=a.paths, batch=min(a.batch, a.paths), seed=a.seed, t_final=a.horizon,
                              compile=not a.no_compile)
    reports = verify_population(sc, cands, vs)
    rows = []
    print(f"example 1, {reports[0].paths} paths of {reports[0].t_final:g} s, seeds {reports[0].seeds[0]}.."
          f"{reports[0].seeds[-1]} (run seed {a.seed}, role verify)")
    print(f"{'c_1':>5} {'zeta':>5} {'kb_1':>5} {'kb_2':>5} {'violating':>10} {'95% bound':>10} {'estimate':>9}  "
          f"{'worst ratios':<24} rms_e_late")
    for (c1, z, k1, k2), r in zip(grid, reports, strict=True):
        est = r.tail_probability
        worst = ", ".join(f"{w:.2f}" for w in r.worst_ratios[:3])
        late = r.metrics["rms_e_late"]
        print(f"{c1:5.2f} {z:5.1f} {k1:5.2f} {k2:5.2f} {r.violations:>5}/{r.paths:<4} {r.upper:10.2e} "
              f"{'-' if est is None else f'{est:9.1e}'}  {worst:<24} {'-' if late is None else f'{late:.3f}'}")
        rows.append({"c1": c1, "zeta": z, "kb1_scale": k1, "kb2_scale": k2, "violations": r.violations, "paths": r.paths, "upper": r.upper,
                     "tail_probability": est, "worst_ratios": r.worst_ratios, "rms_e_late": late,
                     "seeds": r.seeds})
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
