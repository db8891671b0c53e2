"""Metrics (SPEC §6) of the paper's own gains on both paper examples.

    python examples/paper_gains_report.py                    # 1,000 paths, 30 s, dt = 1e-3
    python examples/paper_gains_report.py --paths 64 --horizon 5

Prints one table per example and the scenario's warnings (example 2's printed kc_3 reaches 0).
Uses the fast path (compile=True) in float64; --no-compile runs the plain loop.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import torch

import cfc_torch as C


def report(scenario, paths: int, horizon: float, dt: float, seed: int, compile: bool) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", C.ScenarioWarning)  # the warning is printed from result.warnings
        t0 = time.perf_counter()
        with torch.no_grad():
            res = C.simulate(scenario, scenario.paper_gains, t_final=horizon, dt=dt, n_paths=paths, seed=seed,
                             record_every=None, compile=compile, brownian_bridge=True)
        wall = time.perf_counter() - t0
    m = res.metrics()
    tf = res.t_failed[res.failed]
    tv = res.t_violated[res.violated]
    m.update(
        scenario=scenario.name, horizon_s=horizon, dt=dt, seed=seed, wall_s=round(wall, 1), engine=str(res.engine),
        warnings=list(res.warnings),
        first_violation_s=[float(tv.min()), float(tv.median()), float(tv.max())] if tv.numel() else None,
        failure_time_s=[float(tf.min()), float(tf.median()), float(tf.max())] if tf.numel() else None,
        violating_state=[int((res.peak_x[:, i] >= 1).sum()) for i in range(scenario.n)],
    )
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paths", type=int, default=1000)
    ap.add_argument("--horizon", type=float, default=30.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=20261212)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--json", type=str, default=None, help="also write the figures to this file")
    a = ap.parse_args()
    torch.set_num_threads(1)
    out = []
    for sc in (C.presets.paper_example_1(), C.presets.paper_example_2()):
        m = report(sc, a.paths, a.horizon, a.dt, a.seed, not a.no_compile)
        out.append(m)
        print(f"\n{sc.name} with the paper's gains ({m['paths']} paths, {a.horizon:g} s, dt = {a.dt:g}; "
              f"{m['wall_s']} s, {m['engine']})")
        for w in m["warnings"]:
            print(f"  WARNING: {w}")
        for k in ("rms_e", "rms_e_late", "max_abs_e", "violation_fraction", "violation_upper", "failed_fraction",
                  "rms_u", "max_abs_u", "rms_v", "bridge_expected_extra"):
            print(f"  {k:22s} {m[k]:.4g}")
        print(f"  {'paths over kc_i':22s} {m['violating_state']}  (peak |x_i|/kc_i: "
              f"{', '.join(f'{p:.2f}' for p in m['peak_x'])})")
        print(f"  {'first violation [s]':22s} {m['first_violation_s']}  (min, median, max)")
        print(f"  {'barrier failure [s]':22s} {m['failure_time_s']}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
