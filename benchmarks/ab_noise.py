"""A/B of the seeded noise stream's prefetch, in one process (the VM's speed drifts, so only
alternating runs compare).

    python benchmarks/ab_noise.py [--paths 4096] [--steps 6000] [--threads 1] [--repeats 5]

Times the compiled forward of paper example 1 (f64) three ways, alternating: seeded with the
next block drawn in a background thread (simulate's default), seeded without it, and with the
noise given (drawn before the clock, as the NumPy and torchsde baselines have it). Prints the
best and median M path-steps/s of each.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

import cfc_torch as C
from cfc_torch.noise import NoiseStream

SIM = sys.modules["cfc_torch.simulate"]  # the module (cfc_torch.simulate is also the function)


class _NoPrefetch(NoiseStream):
    def __init__(self, *args, **kwargs):
        kwargs["prefetch"] = False
        super().__init__(*args, **kwargs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paths", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    sc = C.presets.paper_example_1()
    M, steps = a.paths, a.steps
    kw = {"record_every": None, "dtype": torch.float64, "compile": True, "t_final": steps * 1e-3}
    res: dict[str, list[float]] = {"prefetch": [], "no prefetch": [], "noise given": []}
    with torch.no_grad():
        C.simulate(sc, sc.paper_gains, **{**kw, "t_final": 0.01}, n_paths=M, seed=0)  # compile
        eps = C.make_noise(steps, M, seed=0)
        try:
            for _ in range(a.repeats):
                for name, times in res.items():
                    SIM.NoiseStream = _NoPrefetch if name == "no prefetch" else NoiseStream
                    t = time.perf_counter()
                    if name == "noise given":
                        C.simulate(sc, sc.paper_gains, noise=eps, **kw)
                    else:
                        C.simulate(sc, sc.paper_gains, n_paths=M, seed=0, **kw)
                    times.append(M * steps / (time.perf_counter() - t) / 1e6)
        finally:
            SIM.NoiseStream = NoiseStream
    print(f"{M} paths, {steps} steps, f64, {a.threads} thread(s), M path-steps/s (best / median of {a.repeats}):")
    for name, v in res.items():
        print(f"  {name:12s} {max(v):6.2f} / {statistics.median(v):6.2f}")


if __name__ == "__main__":
    main()
