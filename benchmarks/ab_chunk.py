"""A/B of compiling K steps per call against one, forward only, in one process.

    python benchmarks/ab_chunk.py [--paths 4096] [--k 2] [--threads 1] [--repeats 4]

Paper example 1, f64, the engine's pure step (cfc_torch._engine._make_pure) compiled as it is
and unrolled K times in one graph; the two loops alternate over the same 2,000 steps of noise
and must end in the same state. Prints compile time and M path-steps/s of each. (Measured at
4,096 paths: K = 2 gives 4-13 %, not worth a second compiled graph per forward shape; CHANGELOG.md.)
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from cfc_torch import presets
from cfc_torch._engine import _make_pure, pack_gains, pack_state
from cfc_torch._step import StepConfig
from cfc_torch.simulate import _initial_state, _signals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paths", type=int, default=4096)
    ap.add_argument("--k", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=4)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    sc, M, K, N, dtype = presets.paper_example_1(), a.paths, a.k, 2000 // a.k * a.k, torch.float64
    cfg = StepConfig(scenario=sc, dt=sc.dt, barrier_onset=0.8, state_limit=1e6, brownian_bridge=False)
    step = _make_pure(cfg)[0]

    def chunk(S, Bm, sigK, epsK, G):
        for j in range(K):
            S, Bm = step(S, Bm, sigK[j], epsK[j], G)
        return S, Bm

    one = torch.compile(step, dynamic=False, fullgraph=True, options={"cpp_wrapper": True})
    many = torch.compile(chunk, dynamic=False, fullgraph=True, options={"cpp_wrapper": True})
    g = sc.paper_gains.broadcast(sc.n, dtype=dtype, device="cpu")
    G = pack_gains((*(t.t().unsqueeze(-1) for t in g[:4]), g[4], g[5])).contiguous()
    S0, B0 = pack_state(_initial_state(sc, 1, M, dtype, "cpu"))
    sig = _signals(sc, N, sc.dt, dtype, "cpu")
    eps = torch.randn(N, M, sc.plant.r, dtype=dtype, generator=torch.Generator().manual_seed(0))
    rows1 = list(zip(sig[:N].unbind(0), eps.unbind(0)))
    rowsK = [(sig[k : k + K], eps[k : k + K]) for k in range(0, N, K)]
    t0 = time.perf_counter()
    with torch.no_grad():
        one(S0, B0, *rows1[0], G)
        t1 = time.perf_counter()
        many(S0, B0, *rowsK[0], G)
        t2 = time.perf_counter()
    print(f"compile: one step {t1 - t0:.1f} s, {K} steps {t2 - t1:.1f} s")
    res: dict[int, list[float]] = {1: [], K: []}
    with torch.no_grad(), torch.compiler.set_stance(skip_guard_eval_unsafe=True):
        for _ in range(a.repeats):
            for k, fn, rows in ((1, one, rows1), (K, many, rowsK)):
                S, Bm = S0, B0
                t = time.perf_counter()
                for r in rows:
                    S, Bm = fn(S, Bm, *r, G)
                res[k].append(N * M / (time.perf_counter() - t) / 1e6)
                if k == 1:
                    end = S
            assert torch.equal(end.isnan(), S.isnan()) and torch.equal(end.nan_to_num(), S.nan_to_num())
    print(f"{M} paths, f64, {a.threads} thread(s), M path-steps/s (best / median of {a.repeats}); same end state")
    for k, v in res.items():
        print(f"  {k} step(s) per call: {max(v):6.2f} / {statistics.median(v):6.2f}")


if __name__ == "__main__":
    main()
