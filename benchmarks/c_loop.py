"""The compiled torch forward against a scalar C loop of the same scheme, on the same noise.

``benchmarks/c_loop.c`` is paper example 1's closed loop (the paper's structure, float64)
written as a plain scalar C loop, one path after another, built here with
``cc -O3 -march=native``. The compiled forward of `cfc_torch.simulate` (float64, one
intra-op thread, the noise given) runs on the same ε, the two alternating; the script
prints path-steps per second of each, their ratio, and how far the two agree (violation
flags and times, ∫ e² over the late window).

    python benchmarks/c_loop.py                       # 4,096 paths x 3,000 steps, 3 rounds
    python benchmarks/c_loop.py --json benchmarks/results/c_loop.json

Needs a C compiler (``CC``, default ``cc``; torch.compile needs one too).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import platform
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "c_loop.c"
FLAGS = ("-O3", "-march=native", "-shared", "-fPIC")
ROWS = 13  # x_1..3 | w_2, w_3 | zeta_{2,2}, zeta_{3,2} | r_1..3 | theta_1..3
N = 3


class Design(ctypes.Structure):
    """The C side's `Design`: gains, filter and barrier bounds kb_i(t) = offset + amplitude sin(omega t)."""

    _fields_ = [(name, ctypes.c_double * N) for name in ("c", "a", "gamma", "sigma")] + [
        ("zeta", ctypes.c_double), ("zeta_m", ctypes.c_double), ("m_hat", ctypes.c_double)] + [
        (name, ctypes.c_double * N) for name in ("kb_offset", "kb_amplitude", "kb_omega")]


def build(out_dir: Path) -> ctypes.CDLL:
    """Compile c_loop.c into out_dir and load it; a missing compiler is a clear error."""
    cc = os.environ.get("CC", "cc")
    lib = out_dir / "c_loop.so"
    cmd = [cc, *FLAGS, "-o", str(lib), str(SOURCE), "-lm"]
    try:
        subprocess.run(cmd, check=True, capture_output=True, text=True)
    except FileNotFoundError as exc:
        raise SystemExit(f"no C compiler: CC={cc!r} not found; set CC to a C compiler ({exc})") from exc
    except subprocess.CalledProcessError as exc:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{exc.stderr}") from exc
    dll = ctypes.CDLL(str(lib))
    dll.simulate.restype = None
    dll.time_row_doubles.restype = ctypes.c_int64
    return dll


def paper_design() -> Design:
    """Table II gains of example 1 with the printed barrier bounds (SPEC §5); ζ_m by SPEC §3.5."""
    zeta = 20.0
    return Design(c=(5.7,) * N, a=(2.0,) * N, gamma=(1.0,) * N, sigma=(0.1,) * N, zeta=zeta,
                  zeta_m=1.1 * (zeta / 1.5) ** 2, m_hat=1.0, kb_offset=(3.4, 3.9, 6.5),
                  kb_amplitude=(0.2, 0.9, 1.0), kb_omega=(1.0, 1.0, 2.0))


def initial_states(paths: int) -> np.ndarray:
    """(paths, 13): x(0) = 0.01, w = ζ_2 = 0, r(0) = 0.1, θ̂(0) = (0.25, 1.1, 0.5) (SPEC §5)."""
    row = np.array([0.01] * 3 + [0.0] * 4 + [0.1] * 3 + [0.25, 1.1, 0.5])
    return np.tile(row, (paths, 1))


def run_c(dll: ctypes.CDLL, design: Design, eps: np.ndarray, dt: float) -> dict:
    """eps: (paths, steps) float64, one row per path. Returns the final states (paths, 13),
    violation and failure indices (steps + 1: none) and ∫ e² dt over [T/2, T) per path."""
    paths, steps = eps.shape
    eps = np.ascontiguousarray(eps, dtype=np.float64)
    state = initial_states(paths)
    tables = np.empty((steps + 1) * dll.time_row_doubles())
    vio = np.empty(paths, dtype=np.int64)
    fail = np.empty(paths, dtype=np.int64)
    late = np.empty(paths)

    def ptr(a: np.ndarray) -> ctypes.c_void_p:
        return ctypes.c_void_p(a.ctypes.data)

    dll.simulate(ctypes.byref(design), ptr(state), ptr(eps), ctypes.c_int64(paths), ctypes.c_int64(steps),
                 ctypes.c_double(dt), ctypes.c_int64(steps // 2), ptr(tables), ptr(vio), ptr(fail), ptr(late))
    return {"state": state, "violated_at": vio, "failed_at": fail, "int_e2_late": late * dt}


def run_torch(eps: torch.Tensor, dt: float):
    """The compiled float64 forward of the library on given ε (steps, paths, 1)."""
    import cfc_torch as C

    sc = C.presets.paper_example_1()
    with torch.no_grad():
        return C.simulate(sc, sc.paper_gains, t_final=eps.shape[0] * dt, dt=dt, noise=eps, record_every=None,
                          dtype=torch.float64, compile=True)


def agreement(c: dict, res, steps: int, dt: float) -> dict:
    """How far the C loop and the library agree on the same noise."""
    vio_c = c["violated_at"] <= steps
    vio_t = res.violated.numpy()
    t_c = np.where(vio_c, c["violated_at"] * dt, np.inf)
    t_t = res.t_violated.numpy()
    both = vio_c & vio_t
    e2_t = res.int_e2_late.numpy()
    ok = ~vio_c & ~vio_t
    rel = np.abs(c["int_e2_late"][ok] - e2_t[ok]) / np.maximum(np.abs(e2_t[ok]), 1e-300)
    return {"violating_c": int(vio_c.sum()), "violating_torch": int(vio_t.sum()),
            "flags_equal": bool(np.array_equal(vio_c, vio_t)),
            "max_abs_dt_violated": float(np.max(np.abs(t_c[both] - t_t[both]), initial=0.0)),
            "max_rel_int_e2_late": float(np.max(rel, initial=0.0))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paths", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=3, help="alternating timed runs of each")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    a = ap.parse_args()
    for name in ("paths", "steps", "rounds"):
        if getattr(a, name) < 1:
            ap.error(f"--{name} must be at least 1, got {getattr(a, name)}")
    torch.set_num_threads(1)
    import cfc_torch as C

    dt = 1e-3
    eps_t = C.make_noise(a.steps, a.paths, seed=0, dtype=torch.float64)
    eps_c = eps_t[:, :, 0].T.contiguous().numpy()
    with tempfile.TemporaryDirectory() as tmp:
        dll = build(Path(tmp))
        design = paper_design()
        run_torch(eps_t, dt)  # compile the forward for this path count, and a first run of each untimed
        run_c(dll, design, eps_c, dt)
        c_s, t_s = [], []
        for _ in range(a.rounds):
            t0 = time.perf_counter()
            c = run_c(dll, design, eps_c, dt)
            t1 = time.perf_counter()
            res = run_torch(eps_t, dt)
            t2 = time.perf_counter()
            c_s.append(t1 - t0)
            t_s.append(t2 - t1)
    work = a.paths * a.steps
    c_rate, t_rate = work / statistics.median(c_s), work / statistics.median(t_s)
    report = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                          "torch": torch.__version__, "cc_flags": " ".join(FLAGS)},
              "paths": a.paths, "steps": a.steps, "rounds": a.rounds, "engine": str(res.engine),
              "c_seconds": c_s, "torch_seconds": t_s, "c_path_steps_per_s": c_rate,
              "torch_path_steps_per_s": t_rate, "torch_over_c": t_rate / c_rate,
              "agreement": agreement(c, res, a.steps, dt)}
    print(f"{a.paths} paths x {a.steps} steps, float64, one thread, median of {a.rounds} alternating rounds:")
    print(f"  scalar C loop (-O3 -march=native): {c_rate / 1e6:6.2f} M path-steps/s  {c_s}")
    print(f"  compiled torch forward:            {t_rate / 1e6:6.2f} M path-steps/s  {t_s}")
    print(f"  torch / C: {t_rate / c_rate:.2f}x   engine: {res.engine}   agreement: {report['agreement']}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        tmp = a.json.with_suffix(".tmp")
        tmp.write_text(json.dumps(report, indent=1) + "\n")
        tmp.replace(a.json)


if __name__ == "__main__":
    main()
