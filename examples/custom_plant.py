"""Tune your own plant: a user-defined system through the library, then the same through TOML.

The plant is a damped pendulum-like chain of two integrators (n = 2, one Wiener channel):

    dx_1 = (x_2 + 0.1 sin x_1) dt                 + 0.05 dω
    dx_2 = (u - 0.5 x_2 - sin x_1) dt             + 0.1 cos(x_1) dω

tracking x_d = 0.5 sin(0.5 t) with |x_1| < 1.5 + 0.2 sin(0.5 t) and |x_2| < 3 + 0.5 sin t.
`drift` and `diffusion` below are what the TOML file `custom_plant.toml` (next to this file)
names as "custom_plant.py:drift" and "custom_plant.py:diffusion".

Run (small sizes by default; a few minutes at most):

    python examples/custom_plant.py
    python examples/custom_plant.py --iterations 20 --paths 128 --horizon 10 --verify-paths 3000

The same tuning from the command line, with the TOML file:

    cfc-tune --config examples/custom_plant.toml --out runs/custom
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

import cfc_torch
import tuning

HERE = Path(__file__).resolve().parent


def drift(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """f(t, x) without the chain terms: x (paths, 2) -> (paths, 2)."""
    x1, x2 = x.unbind(-1)
    return torch.stack([0.1 * torch.sin(x1), -0.5 * x2 - torch.sin(x1)], dim=-1)


def diffusion(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """h(t, x): x (paths, 2) -> (paths, 2, 1), row i is h_i^T."""
    x1, _ = x.unbind(-1)
    return torch.stack([0.05 + 0.0 * x1, 0.1 * torch.cos(x1)], dim=-1)[..., None]


def scenario() -> cfc_torch.Scenario:
    """The scenario built with the library (custom_plant.toml describes the same one)."""
    return cfc_torch.Scenario(
        name="custom-pendulum",
        plant=cfc_torch.Plant(drift=drift, diffusion=diffusion, n=2, r=1, name="pendulum"),
        reference=cfc_torch.sines([0.0], [0.5], [0.5]),
        kc=cfc_torch.sines([1.5, 3.0], [0.2, 0.5], [0.5, 1.0]),
        kb=cfc_torch.sines([1.0, 2.0], [0.1, 0.0], [1.0, 0.0]),
        dead_zone=cfc_torch.DeadZone(c_r=0.2, c_l=-0.3, m_r=1.0, m_l=1.0),
        initial=cfc_torch.InitialState(x=[0.0, 0.0], theta=[0.1, 0.1], r=[0.0, 0.0]),
        t_final=10.0,
        dt=1e-3,
    )


START = cfc_torch.Gains(c=[3.0, 3.0], a=[2.0, 2.0], gamma=[1.0, 1.0], sigma=[0.1, 0.1], zeta=20.0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--paths", type=int, default=32)
    p.add_argument("--horizon", type=float, default=1.0, help="horizon of tuning and verification, seconds")
    p.add_argument("--verify-paths", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    # 1. Through the library.
    sc = scenario()
    space = tuning.GainSpace(start=START, n=sc.n, tune=("c", "zeta"))
    settings = tuning.TunerSettings(iterations=args.iterations, paths=args.paths, horizon=args.horizon,
                                    check_every=max(1, args.iterations // 2), check_paths=2 * args.paths,
                                    seed=args.seed)
    vs = tuning.VerificationSettings(paths=args.verify_paths, batch=min(1000, args.verify_paths), level=0.05,
                                     t_final=args.horizon, seed=args.seed)
    result = tuning.tune(sc, space, settings=settings, verification=vs)
    outcome = tuning.select_and_verify(sc, result.gains, source=result.source, start=START,
                                       start_passed_check=result.start_passed_check, references={}, verification=vs)
    print("library: tuned", outcome.source, outcome.gains.to_dict())
    print(tuning.comparison_table(outcome.table))
    print(outcome.report.line())

    # 2. The same scenario from the TOML file: same plant functions, same bounds, same noise.
    cfg = tuning.load_config(HERE / "custom_plant.toml")
    a = cfc_torch.simulate(sc, START, t_final=0.2, n_paths=8, seed=1, record_every=None)
    b = cfc_torch.simulate(cfg.scenario, cfg.start, t_final=0.2, n_paths=8, seed=1, record_every=None)
    same = bool(torch.equal(a.int_e2, b.int_e2))
    print(f"TOML scenario {cfg.scenario.name!r} reproduces the library one: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
