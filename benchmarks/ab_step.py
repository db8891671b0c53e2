"""A/B of inductor options for the compiled step, both variants in one process.

The shared VM's speed drifts by up to 1.6x between runs, so two option sets are compared
only side by side: both are compiled in this process and timed alternately, REPEATS rounds of
STEPS calls each, on paper example 1 (forward and VJP per step, guards skipped as in a
rollout). Prints min and median us/step per variant and the largest difference between their
VJP outputs (0.0: bit-identical). Not a test: a tool for choosing options (see
cfc_torch/_engine.py, get_engine).

    python benchmarks/ab_step.py --paths 256 --b-vjp '{"max_fusion_size": 16}'
    python benchmarks/ab_step.py --paths 4096 --dtype float32 --a-vjp '{}' --b-vjp '{"memory_planning": true}'

Without --a-vjp / --b-vjp a variant's VJP gets the engine's options for the chosen wrapper
(`cfc_torch._engine.vjp_options`). Options given replace them, on top of
realize_reads_threshold=1 (pass --a-vjp '{}' for that alone, the engine's first VJP option).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from cfc_torch import presets
from cfc_torch._engine import _make_pure, pack_gains, pack_state, vjp_options
from cfc_torch.simulate import _initial_state, _signals, _step_setup

def mark_paths_dynamic(args: tuple) -> None:
    """Mark the path dimension of a forward call's (S (D, P, M), Bm (2, P, M), sig, eps (M, r), G)
    as a symbol (`torch._dynamo.maybe_mark_dynamic`): one graph for every path count."""
    S, Bm, _, eps, _ = args
    for t, d in ((S, 2), (Bm, 2), (eps, 0)):
        torch._dynamo.maybe_mark_dynamic(t, d)


def _options(text: str, field: str) -> dict:
    try:
        opts = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SystemExit(f"{field} = {text!r} is not JSON ({exc}); pass e.g. '{{\"max_fusion_size\": 16}}'") from exc
    if not isinstance(opts, dict):
        raise SystemExit(f"{field} = {text!r} is not a JSON object; pass e.g. '{{\"max_fusion_size\": 16}}'")
    return opts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paths", type=int, default=256)
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    ap.add_argument("--steps", type=int, default=1000, help="calls per timing round")
    ap.add_argument("--repeats", type=int, default=5, help="alternating rounds per variant")
    ap.add_argument("--a-fwd", default="{}", help="JSON inductor options for variant A's forward")
    ap.add_argument("--b-fwd", default="{}")
    ap.add_argument("--a-vjp", help="JSON inductor options for A's VJP (default: the engine's)")
    ap.add_argument("--b-vjp")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--b-dynamic", action="store_true", help="compile B's forward with a symbolic path dimension "
                    "(the engine's default) and A's specialised to --paths")
    ap.add_argument("--python-wrapper", action="store_true", help="inductor's Python wrapper (the fallback) instead of the C++ one")
    a = ap.parse_args()
    if a.paths < 1 or a.steps < 1 or a.repeats < 1:
        raise SystemExit(f"--paths {a.paths}, --steps {a.steps}, --repeats {a.repeats}: each must be >= 1")
    torch.set_num_threads(a.threads)
    dtype = getattr(torch, a.dtype)
    sc = presets.paper_example_1()
    g, cfg, basis = _step_setup(sc, sc.paper_gains, 1, dtype, "cpu", dt=sc.dt, barrier_onset=0.8, state_limit=1e6,
                                brownian_bridge=False)
    variants = {}
    engine_vjp = json.dumps(vjp_options(not a.python_wrapper))
    for name, fo, vo in (("A", a.a_fwd, a.a_vjp or engine_vjp), ("B", a.b_fwd, a.b_vjp or engine_vjp)):
        f, _, v = _make_pure(cfg)
        fopt = {"cpp_wrapper": not a.python_wrapper, **_options(fo, f"--{name.lower()}-fwd")}
        vopt = {"cpp_wrapper": not a.python_wrapper, "realize_reads_threshold": 1, **_options(vo, f"--{name.lower()}-vjp")}
        dyn = None if name == "B" and a.b_dynamic else False
        variants[name] = (torch.compile(f, dynamic=dyn, fullgraph=True, options=fopt),
                          torch.compile(v, dynamic=False, fullgraph=True, options=vopt), fopt, vopt)
    S, Bm = pack_state(_initial_state(sc, 1, a.paths, dtype, "cpu", g[8]))
    G = pack_gains(g).contiguous()
    rows = max(min(a.steps, 1000), 50)
    sig = _signals(sc, rows, sc.dt, basis, dtype, "cpu").unbind(0)
    eps = torch.randn(rows, a.paths, sc.plant.r, dtype=dtype, generator=torch.Generator().manual_seed(0)).unbind(0)
    cot, acc = torch.ones_like(S), torch.zeros_like(G)
    times = {k: ([], []) for k in variants}
    with torch.no_grad():
        fw = variants["A"][0]
        for k in range(50):  # away from the initial state, where many branches are flat
            S, Bm = fw(S, Bm, sig[k], eps[k], G)
        t0 = time.perf_counter()
        outs = {}
        for k, (fw, vj, *_) in variants.items():
            outs[k] = vj(S, Bm, sig[0], eps[0], G, cot, acc)
            args = (S.clone(), Bm.clone(), sig[0].clone(), eps[0].clone(), G.clone())
            if k == "B" and a.b_dynamic:
                mark_paths_dynamic(args)
            fw(*args)
        print(f"compiled both variants in {time.perf_counter() - t0:.0f} s")
        with torch.compiler.set_stance(skip_guard_eval_unsafe=True):
            for _ in range(a.repeats):
                for name, (fw, vj, *_) in variants.items():
                    t0 = time.perf_counter()
                    for k in range(a.steps):
                        fw(S, Bm, sig[k % rows], eps[k % rows], G)
                    t1 = time.perf_counter()
                    for k in range(a.steps):
                        vj(S, Bm, sig[k % rows], eps[k % rows], G, cot, acc)
                    t2 = time.perf_counter()
                    times[name][0].append(1e6 * (t1 - t0) / a.steps)
                    times[name][1].append(1e6 * (t2 - t1) / a.steps)
    diff = max((x - y).abs().max().item() for x, y in zip(outs["A"], outs["B"], strict=True))
    print(f"paper example 1, {a.paths} paths, {a.dtype}, {a.threads} thread(s); largest VJP difference A - B: {diff:.3g}")
    for name, (f_, v_) in times.items():
        _, _, fopt, vopt = variants[name]
        print(f"{name}: forward min {min(f_):7.1f} median {statistics.median(f_):7.1f} | "
              f"vjp min {min(v_):7.1f} median {statistics.median(v_):7.1f} us/step   fwd {fopt} vjp {vopt}")
    ratio = statistics.median(times["A"][1]) / statistics.median(times["B"][1])
    print(f"vjp median A / B: {ratio:.2f}x")


if __name__ == "__main__":
    main()
