"""One noise path of example 1 that breaks kc_3 for nearly every gain set of a wide grid.

    python examples/rare_excursion.py                 # path 707 of noise seed 100,002, 48 gain sets, 30 s (~1 min)
    python examples/rare_excursion.py --seed 100000 --path 26

The path is the 708th of the first check batch of run seed 0 (tuning.seeds: role "check",
batch 2). On it a sustained run of positive noise lets x_1 drift ~0.9 above x_d; x_2 then
swings to about -2.4 and x_3, which must follow the derivative of α_2 (gain ~kb_2⁴/4 ≈ 100 on
ξ_2, whose noise scales with x_1 x_2), overshoots kc_3. 47 of the 48 (c_1, c_2, ζ) of the grid
below (a_i = 2, γ_i = 1, σ_i = 0.1, c_3 = 2) break the bound on it (measured; the 48th peaks at
0.98): such rare excursions, about one path in 10⁴, set a floor under the violation
probability that no gain in this range removes.
Prints the worst ratio max_i max_t |x_i|/kc_i (>= 1: violated) per gain set.
"""

from __future__ import annotations

import argparse
import itertools

import torch

import cfc_torch as C


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=100_002, help="noise seed of the batch (default 100002)")
    p.add_argument("--batch", type=int, default=1000, help="paths in that batch (default 1000)")
    p.add_argument("--path", type=int, default=707, help="index of the path in the batch (default 707)")
    p.add_argument("--horizon", type=float, default=30.0)
    p.add_argument("--c1", default="1.6,2.0,2.5,3.0")
    p.add_argument("--c2", default="1.6,3.0,6.0")
    p.add_argument("--zeta", default="7,9,12,20")
    a = p.parse_args(argv)
    if not 0 <= a.path < a.batch:
        p.error(f"--path {a.path} is outside the batch of {a.batch} paths; give 0 <= path < batch")
    torch.set_num_threads(1)
    sc = C.presets.paper_example_1()
    steps = round(a.horizon / sc.dt)
    eps = C.make_noise(steps, a.batch, 1, seed=a.seed)[:, a.path: a.path + 1]  # the same draws simulate makes
    vals = [[float(v) for v in s.split(",")] for s in (a.c1, a.c2, a.zeta)]
    grid = list(itertools.product(*vals))
    pop = C.Gains(c=[[c1, c2, 2.0] for c1, c2, _ in grid], a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3,
                  zeta=[z for *_, z in grid])
    with torch.no_grad():
        res = C.simulate(sc, pop, t_final=steps * sc.dt, noise=eps, record_every=None)
    worst = torch.maximum(res.peak_x.max(-1).values, res.peak_xi.max(-1).values)[:, 0]
    print(f"noise seed {a.seed}, path {a.path} of {a.batch}, {steps * sc.dt:g} s")
    print(f"{'c_1':>5} {'c_2':>5} {'zeta':>5}  worst ratio  violated at")
    for (c1, c2, z), w, tv in zip(grid, worst.tolist(), res.t_violated[:, 0].tolist(), strict=True):
        print(f"{c1:5.2f} {c2:5.2f} {z:5.1f}  {w:11.3f}  {'-' if tv == float('inf') else f'{tv:.2f} s'}")
    n_bad = int((worst >= 1).sum())
    print(f"{n_bad} of {len(grid)} gain sets violate on this path (smallest worst ratio {float(worst.min()):.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
