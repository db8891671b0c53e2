"""A/B of a plant's layout, in one process (the VM's speed drifts, so only alternating runs compare).

    python benchmarks/plant_layout.py [--paths 256 4096] [--steps 1000] [--repeats 5] [--threads 1]

Paper example 1's plant written two ways, the same maths:
- natural: the preset's own plant (``cfc_torch.presets.example_1_drift``, ``example_1_diffusion``):
  ``x1, x2, x3 = x.unbind(-1)`` ... ``torch.stack([...], dim=-1)``;
- channels-first: ``x1, x2, x3 = x.T`` ... ``torch.stack([...], dim=0).T`` (rows of the
  library's channels-first carry).
Each runs through ``simulate(compile=True)``: the forward (record_every=None, no gradient) and a
gradient (the fused adjoint, "compiled + adjoint"), on the same noise (drawn before the clock),
float64. Prints the median and best M path-steps/s of each and the ratio natural / channels-first
(median of the per-repeat ratios), from wall-clock time and from the process's CPU time (on a
shared machine the CPU time is the steadier measure: waiting for a core does not count).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import torch

import cfc_torch as C


def channels_first_drift(t, x):
    x1, x2, x3 = x.T
    return torch.stack([0.2 * (x2 + x3) + torch.cos(x2), 0.1 * torch.cos((x1 + x3) * x2) + torch.sin(x1 * x3),
                        x2 * x3 + torch.sin(x2) * torch.cos(x1)], dim=0).T


def channels_first_diffusion(t, x):
    x1, x2, x3 = x.T
    return torch.stack([0.3 * (0.2 + torch.sin(x1)), 0.3 * x1 * x2, 0.1 * (1.0 + torch.cos(x3))], dim=0).T[..., None]


def scenarios() -> dict[str, C.Scenario]:
    base = C.presets.paper_example_1()
    return {
        name: dataclasses.replace(base, plant=C.Plant(drift=f, diffusion=h, n=3, r=1, name=name))
        for name, f, h in (("natural", C.presets.example_1_drift, C.presets.example_1_diffusion),
                           ("channels-first", channels_first_drift, channels_first_diffusion))
    }


def forward(sc: C.Scenario, eps: torch.Tensor) -> tuple[float, float]:
    """(wall, CPU) seconds of a compiled forward without gradient."""
    with torch.no_grad():
        t, c = time.perf_counter(), time.process_time()
        res = C.simulate(sc, sc.paper_gains, noise=eps, t_final=eps.shape[0] * sc.dt, record_every=None,
                         compile=True)
        times = time.perf_counter() - t, time.process_time() - c
    assert res.engine.kind is C.EngineKind.COMPILED, str(res.engine)
    return times


def gradient(sc: C.Scenario, eps: torch.Tensor) -> tuple[float, float]:
    """(wall, CPU) seconds of a compiled forward and its fused adjoint (a cost's gradient)."""
    pg = sc.paper_gains
    leaves = {k: getattr(pg, k).clone().requires_grad_(True) for k in ("c", "a", "gamma", "sigma", "zeta")}
    t, c = time.perf_counter(), time.process_time()
    res = C.simulate(sc, C.Gains(**leaves), noise=eps, t_final=eps.shape[0] * sc.dt, record_every=None,
                     compile=True)
    (res.int_e2.mean() + 1e-3 * res.int_u2.mean() + res.barrier_x.mean() + res.peak_x.sum()).backward()
    times = time.perf_counter() - t, time.process_time() - c
    assert res.engine.kind is C.EngineKind.COMPILED_ADJOINT, str(res.engine)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paths", type=int, nargs="+", default=[256, 4096])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    scs = scenarios()
    print(f"paper example 1, {a.steps} steps, f64, {a.threads} thread(s), {a.repeats} alternating repeats; "
          "M path-steps/s (median / best)")
    for M in a.paths:
        eps = C.make_noise(a.steps, M, seed=0)
        for mode, fn in (("forward", forward), ("gradient", gradient)):
            for sc in scs.values():  # compile (and warm) each variant before the clock
                fn(sc, eps[:10])
                fn(sc, eps)
            rates: dict[str, list[tuple[float, float]]] = {name: [] for name in scs}
            for _ in range(a.repeats):
                for name, sc in scs.items():
                    rates[name].append(tuple(M * a.steps / s / 1e6 for s in fn(sc, eps)))
            for clock, j in (("wall", 0), ("cpu", 1)):
                nat, cf = ([r[j] for r in rates[name]] for name in ("natural", "channels-first"))
                ratio = statistics.median(x / y for x, y in zip(nat, cf, strict=True))
                print(f"{M:5d} paths {mode:8s} {clock:4s}  natural {statistics.median(nat):.3f} / {max(nat):.3f}  "
                      f"channels-first {statistics.median(cf):.3f} / {max(cf):.3f}  natural/channels-first {ratio:.3f}",
                      flush=True)


if __name__ == "__main__":
    main()
