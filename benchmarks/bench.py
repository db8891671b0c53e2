"""Speed and memory of the closed loop, side by side against baselines (docs/performance.md).

    python benchmarks/bench.py                 # full CPU run (~15-25 min on 2 cores)
    python benchmarks/bench.py --quick         # smaller sizes, a few minutes
    python benchmarks/bench.py --gpu           # add CUDA figures up to 1e6 paths (if a GPU exists)
    python benchmarks/bench.py --only gpu      # the CUDA figures alone (a few minutes on a GPU host)

Prints one table and writes benchmarks/results/<host>.json. Figures, never assertions:
tests check that the fast path equals the plain one, not how fast it is.

Forward throughput is path-steps per second, paper example 1, paper gains, dt = 1e-3,
timed after a warm-up call (compilation excluded; compile time is reported apart).
Baselines: a plain NumPy loop of the same scheme (benchmarks/numpy_loop.py) and the same
closed loop as a torchsde SDE (torchsde.sdeint, Euler, same dt), both with pre-drawn noise;
the compiled rows time simulate drawing its seeded noise inside the clock, plus one f64 row
("given") with the noise pre-drawn as the baselines have it.
Gradients: d/d(all gains) of the tuning-style cost mean(∫e²) + 1e-3 mean(∫u²) over 30 s,
each case in a fresh subprocess so that its peak RSS is its own.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _scenario():
    import cfc_torch as C

    return C, C.presets.paper_example_1()


def cfc_forward(M: int, steps: int, dtype, compile: bool, device="cpu", rng="cpu", given: bool = False) -> dict:
    """Forward throughput of simulate. given: ε drawn before the clock starts, as the baselines get
    it; otherwise simulate draws it from a seed inside the timing (rng: where, cfc_torch.noise)."""
    C, sc = _scenario()
    kw = dict(record_every=None, dtype=dtype, compile=compile, device=device)
    sync = torch.cuda.synchronize if str(device).startswith("cuda") else (lambda: None)
    t0 = time.perf_counter()
    with torch.no_grad():
        C.simulate(sc, sc.paper_gains, t_final=2e-3 * 5, n_paths=M, seed=0, rng=rng, **kw)  # warm-up / compile
        if given:
            noise = {"noise": C.make_noise(steps, M, seed=0, dtype=dtype, device=device, rng=rng)}
        else:
            noise = {"n_paths": M, "seed": 0, "rng": rng}
        sync()
        t1 = time.perf_counter()
        res = C.simulate(sc, sc.paper_gains, t_final=steps * 1e-3, **noise, **kw)
        sync()
    t2 = time.perf_counter()
    return {"path_steps_per_s": M * steps / (t2 - t1), "seconds": t2 - t1, "warmup_s": t1 - t0,
            "steps": steps, "engine": str(res.engine), "noise": "given" if given else f"seeded ({rng})"}


def numpy_forward(M: int, steps: int) -> dict:
    from numpy_loop import paper_gains, simulate_numpy

    eps = np.random.default_rng(0).standard_normal((steps, M, 1))
    t0 = time.perf_counter()
    simulate_numpy(1, paper_gains(1), eps, 1e-3)
    el = time.perf_counter() - t0
    return {"path_steps_per_s": M * steps / el, "seconds": el, "steps": steps}


def torchsde_forward(M: int, steps: int) -> dict:
    try:
        import torchsde  # noqa: F401
        from torchsde_loop import simulate_torchsde
    except ImportError as exc:
        return {"error": f"torchsde not installed ({exc}); pip install torchsde"}
    eps = torch.randn(steps, M, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    t0 = time.perf_counter()
    simulate_torchsde(1, None, M, steps * 1e-3, 1e-3, seed=0, eps=eps, bm="grid")
    el = time.perf_counter() - t0
    return {"path_steps_per_s": M * steps / el, "seconds": el, "steps": steps}


def grad_case(M: int, T: float, dtype_name: str, engine: str, segment: int | None) -> dict:
    """One gradient, in this process (called in a subprocess by main)."""
    C, sc = _scenario()
    dtype = {"float64": torch.float64, "float32": torch.float32}[dtype_name]
    pg = sc.paper_gains
    leaves = {k: getattr(pg, k).clone().requires_grad_(True) for k in ("c", "a", "gamma", "sigma", "zeta")}
    G = C.Gains(**leaves)
    compile = engine == "compiled"
    kw = dict(n_paths=M, seed=1, record_every=None, dtype=dtype, compile=compile, checkpoint_every=segment)
    t0 = time.perf_counter()
    r = C.simulate(sc, G, t_final=0.02, **kw)
    (r.int_e2.mean() + r.int_u2.mean()).backward()  # warm-up / compile of forward and VJP
    t1 = time.perf_counter()
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    first = None
    for rep in range(2 if compile else 1):
        # Twice: the first gradient of a shape allocates (page-faults) its state store, the
        # next ones reuse it, as the tuner's hundreds of gradients do.
        for v in leaves.values():
            v.grad = None
        rss0 = _rss_now()
        t2 = time.perf_counter()
        res = C.simulate(sc, G, t_final=T, **kw)
        J = res.int_e2.mean() + 1e-3 * res.int_u2.mean()
        t3 = time.perf_counter()
        rss_fwd = _rss_now()  # the rollout's stored states are all held here: the gradient's high-water mark
        J.backward()
        t4 = time.perf_counter()
        if first is None:  # memory: the first gradient's (the later ones reuse its store)
            first, rss_first = t4 - t2, (rss0, rss_fwd)
    rss0, rss_fwd = rss_first
    with torch.no_grad():
        t5 = time.perf_counter()
        C.simulate(sc, G, t_final=T, **{**kw, "checkpoint_every": None})
        t6 = time.perf_counter()
    return {
        "paths": M, "horizon_s": T, "dtype": dtype_name, "engine": str(res.engine), "segment": segment,
        "warmup_s": t1 - t0, "first_gradient_s": first, "forward_s": t3 - t2, "backward_s": t4 - t3, "gradient_s": t4 - t2,
        "plain_forward_s": t6 - t5, "backward_over_forward": (t4 - t3) / (t3 - t2),
        "gradient_over_plain_forward": (t4 - t2) / (t6 - t5),
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "rss_after_forward_gib": rss_fwd / 2**30, "rss_before_forward_gib": rss0 / 2**30,
        "rss_before_gib": rss_before / 2**20,
        "dJ_dc": leaves["c"].grad.tolist(), "J": float(J),
    }


def _rss_now() -> int:
    """Current resident set size in bytes (Linux /proc; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):
        return 0


def _sub(args: list[str], threads: int, extra_env: dict[str, str] | None = None) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), **(extra_env or {}))
    out = subprocess.run([sys.executable, __file__, *args, "--threads", str(threads)], capture_output=True,
                         text=True, env=env)
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"rc {out.returncode}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a few minutes)")
    ap.add_argument("--gpu", action="store_true", help="add CUDA figures (needs a GPU)")
    ap.add_argument("--threads", type=int, default=1, help="intra-op threads (1 is fastest here)")
    ap.add_argument("--out", type=Path, default=None, help="JSON path (default benchmarks/results/<host>.json)")
    ap.add_argument("--skip-baselines", action="store_true")
    ap.add_argument("--only", choices=("forward", "gradient", "gpu"),
                    help="run one section (merged into an existing --out); gpu: the CUDA rows alone")
    ap.add_argument("--grad-case", nargs=5, metavar=("M", "T", "DTYPE", "ENGINE", "SEGMENT"), help=argparse.SUPPRESS)
    ap.add_argument("--forward-case", nargs=5, metavar=("M", "STEPS", "DTYPE", "THREADS", "NOISE"),
                    help=argparse.SUPPRESS)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.grad_case:
        M, T, dt_name, engine, seg = a.grad_case
        r = grad_case(int(M), float(T), dt_name, engine, None if seg in ("none", "auto") else int(seg))
        r["segment"] = seg if seg in ("none", "auto") else int(seg)
        r["cpp_wrapper"] = os.environ.get("CFC_TORCH_CPP_WRAPPER", "1") != "0"
        print(json.dumps(r))
        return
    if a.forward_case:
        M, steps, dt_name, _, noise = a.forward_case
        dtype = {"float64": torch.float64, "float32": torch.float32}[dt_name]
        print(json.dumps(cfc_forward(int(M), int(steps), dtype, True, given=noise == "given")))
        return

    quick = a.quick
    report: dict = {
        "machine": {"host": platform.node(), "cpu": platform.processor() or platform.machine(),
                    "cores": os.cpu_count(), "torch": torch.__version__, "python": platform.python_version(),
                    "threads": a.threads},
        "forward": [], "threads": [], "gradient": [], "gpu": [],
    }
    out = a.out or HERE / "results" / f"{platform.node() or 'machine'}.json"
    if a.only and out.exists():
        old = json.loads(out.read_text())
        for key in ("forward", "threads", "gradient", "gpu"):
            if key in old and key not in {"forward": ("forward", "threads"), "gradient": ("gradient",),
                                          "gpu": ("gpu",)}[a.only]:
                report[key] = old[key]
    sizes = [256, 4096] if quick else [256, 4096, 65536]
    if a.only in ("gradient", "gpu"):
        sizes = []
    for M in sizes:
        steps = {256: 3000, 4096: 3000, 65536: 1000}[M] // (3 if quick else 1)  # whole noise blocks (BLOCK)
        row = {"paths": M, "steps": steps}
        row["cfc_compiled_f64"] = cfc_forward(M, steps, torch.float64, True)
        row["cfc_compiled_f64_given"] = cfc_forward(M, steps, torch.float64, True, given=True)
        row["cfc_compiled_f32"] = cfc_forward(M, steps, torch.float32, True)
        row["cfc_eager_f64"] = cfc_forward(M, max(50, steps // 10), torch.float64, False)
        if not a.skip_baselines:
            row["numpy_f64"] = numpy_forward(M, max(50, steps // 5))
            row["torchsde_f64"] = torchsde_forward(M, max(50, steps // 5))
        report["forward"].append(row)
        _print_forward(row)
    numpy_4096 = next((row.get("numpy_f64", {}).get("path_steps_per_s") for row in report["forward"]
                       if row["paths"] == 4096), None)
    for dtn in ("float64", "float32") if a.only in (None, "forward") else ():
        for th in (1, 2):
            for noise in ("seeded", "given"):
                r = _sub(["--forward-case", "4096", str(1000 if quick else 3000), dtn, str(th), noise], th)
                report["threads"].append({"threads": th, "dtype": dtn, **r})
                v = r.get("path_steps_per_s", float("nan"))
                vs = f" ({v / numpy_4096:.1f}x the NumPy loop)" if numpy_4096 else ""
                print(f"threads={th}: compiled {dtn} 4096 paths, noise {noise}: {v / 1e6:.3f} M path-steps/s{vs}")
    T = 10.0 if quick else 30.0
    # (paths, dtype, engine, segment, C++ wrapper). "auto": every state kept when they fit in
    # cfc_torch._adjoint.STORE_ALL_BYTES, else segments of 100 (the default); 100: always
    # segments (the memory/time trade-off); cpp False: inductor's Python wrapper (the baseline).
    cases = [(256, "float64", "compiled", "auto", True), (256, "float32", "compiled", "auto", True),
             (256, "float64", "compiled", "100", True), (256, "float64", "compiled", "auto", False),
             (1024, "float64", "compiled", "auto", True), (1024, "float32", "compiled", "auto", True)]
    if quick:
        cases = cases[:2]
    if a.only in ("forward", "gpu"):
        cases = []
    for M, dtn, eng, seg, cpp in cases:
        r = _sub(["--grad-case", str(M), str(T), dtn, eng, seg], a.threads,
                 None if cpp else {"CFC_TORCH_CPP_WRAPPER": "0"})
        report["gradient"].append(r)
        _print_grad(r)
    # Eager autograd baseline over a short horizon (its 30 s cost is ~steps x this per-step time).
    if a.only in (None, "gradient"):
        r = _sub(["--grad-case", "256", "1.0", "float64", "eager", "none"], a.threads)
        report["gradient"].append(r)
        _print_grad(r)
    if (a.gpu or a.only == "gpu") and not torch.cuda.is_available():
        print("no CUDA device: GPU rows skipped", file=sys.stderr)
    elif a.gpu or a.only == "gpu":
        report["machine"]["gpu"] = torch.cuda.get_device_name(0)
        # Noise drawn on the GPU (rng="device"); one row with the CPU stream shows its cap. Four
        # compiled shapes (the step is compiled per paths and dtype, not per noise source).
        gpu_cases = [(10_000, torch.float32, "cpu"), (10_000, torch.float32, "device"),
                     (100_000, torch.float32, "device"), (1_000_000, torch.float32, "device"),
                     (1_000_000, torch.float64, "device")]
        for M, dtype, rng in gpu_cases:
            torch.cuda.reset_peak_memory_stats()
            r = cfc_forward(M, 1000, dtype, True, device="cuda", rng=rng)
            r["peak_gpu_mem_gib"] = torch.cuda.max_memory_allocated() / 2**30
            report["gpu"].append({"paths": M, "dtype": str(dtype), **r})
            print(f"GPU {M} paths {dtype}, noise drawn on {rng}: {r['path_steps_per_s'] / 1e9:.3f} G path-steps/s")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=2))
    os.replace(tmp, out)
    print(f"wrote {out}")


def _print_forward(row: dict) -> None:
    base = row["cfc_compiled_f64"]["path_steps_per_s"]
    parts = [f"paths={row['paths']:>6}"]
    for k in ("cfc_compiled_f64", "cfc_compiled_f64_given", "cfc_compiled_f32", "cfc_eager_f64", "numpy_f64",
              "torchsde_f64"):
        if k in row and "path_steps_per_s" in row[k]:
            v = row[k]["path_steps_per_s"]
            if k == "cfc_compiled_f64":
                parts.append(f"{k}={v / 1e6:.3f}M")
            else:
                rel = f"{base / v:.1f}x slower" if v <= base else f"{v / base:.2f}x faster"
                parts.append(f"{k}={v / 1e6:.3f}M ({rel} than compiled f64)")
        elif k in row:
            parts.append(f"{k}: {row[k].get('error')}")
    print("forward " + " | ".join(parts), flush=True)


def _print_grad(r: dict) -> None:
    if "error" in r:
        print(f"gradient: error {r['error']}")
        return
    how = f"segment {r.get('segment')}, {'C++' if r.get('cpp_wrapper', True) else 'Python'} wrapper"
    first = f", first of this shape {r['first_gradient_s']:.1f} s" if r.get("first_gradient_s") is not None else ""
    print(f"gradient {r['paths']} paths, {r['horizon_s']} s, {r['dtype']}, {r['engine']} ({how}): total {r['gradient_s']:.1f} s{first} "
          f"(forward {r['forward_s']:.1f} s, backward {r['backward_s']:.1f} s, bwd/fwd {r['backward_over_forward']:.2f}, "
          f"gradient/plain forward {r['gradient_over_plain_forward']:.2f}), RSS {r.get('rss_before_forward_gib', 0):.2f} -> "
          f"{r.get('rss_after_forward_gib', 0):.2f} GiB over the forward (peak incl. compiling {r['peak_rss_gib']:.2f})",
          flush=True)


if __name__ == "__main__":
    main()
