"""Why the paper's structure tracks with a bias: mean and spread of e over [T/2, T] for the paper's
gains, the shipped tuned design and perturbations of it, all on the same noise.

    python examples/tracking_bias.py --paths 1000 --json docs/figures/tracking_bias.json

Rows: the paper's gains; the shipped tuned design (examples/results/paper_example_1_tuned.json);
that design with σ_i = 1e-6, with γ_i x 10, with a_1 = 0.5 (each moves θ̂_1 several-fold), with
c_1 x 2 and with kb_1 x 0.6; then two what-ifs that are not the plant: the same design with the
noise switched off, and with cos x_2 taken out of f_1. The first group shows that the adaptation
leaves the bias where it is; c_1 and kb_1 move it; the what-ifs show it is the drift's
non-vanishing part, not the noise.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

import cfc_torch as C

ROOT = Path(__file__).resolve().parents[1]


def _drift_without_cos(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    f = C.presets.example_1_drift(t, x)
    return torch.stack([f[:, 0] - torch.cos(x[:, 1]), f[:, 1], f[:, 2]], dim=-1)


def _no_noise(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(C.presets.example_1_diffusion(t, x))


def _row(res: C.Result, p: int | None) -> dict:
    m = res.metrics_per_candidate()[p or 0]
    e_pos = (res.mean_e_late if p is None else res.mean_e_late[p]) > 0
    return {"mean_e_late": m["mean_e_late"], "sd_e_late": m["sd_e_late"], "rms_e_late": m["rms_e_late"],
            "bias_share": m["mean_e_late"] ** 2 / m["rms_e_late"] ** 2, "paths_with_positive_mean": float(e_pos.double().mean()),
            "violations": m["violations"], "paths": m["paths"]}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=12345, help="noise seed (outside every tuning role)")
    ap.add_argument("--horizon", type=float, default=30.0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    sc = C.presets.paper_example_1()
    tuned = C.load_design((ROOT / "examples/results/paper_example_1_tuned.json").read_text()).gains
    kb1 = dataclasses.replace(tuned.kb, offset=tuned.kb.offset * torch.tensor([0.6, 1.0, 1.0], dtype=torch.float64),
                              amplitude=tuned.kb.amplitude * torch.tensor([[0.6], [1.0], [1.0]], dtype=torch.float64))
    c2 = tuned.c.clone()
    c2[0] *= 2
    a1 = tuned.a.clone()
    a1[0] = 0.5
    rows = {
        "paper gains": sc.paper_gains.with_kb(sc.kb),
        "tuned (shipped)": tuned,
        "tuned, sigma_i = 1e-6": dataclasses.replace(tuned, sigma=torch.full((3,), 1e-6, dtype=torch.float64)),
        "tuned, gamma_i x 10": dataclasses.replace(tuned, gamma=tuned.gamma * 10),
        "tuned, a_1 = 0.5": dataclasses.replace(tuned, a=a1),
        "tuned, c_1 x 2": dataclasses.replace(tuned, c=c2),
        "tuned, kb_1 x 0.6": tuned.with_kb(kb1),
    }
    kw = dict(t_final=args.horizon, n_paths=args.paths, seed=args.seed, record_every=None, compile=True)
    t0 = time.perf_counter()
    with torch.no_grad():
        res = C.simulate(sc, C.Gains.stack(list(rows.values())), **kw)
        out = {name: _row(res, p) for p, name in enumerate(rows)}
        for name, plant in (("what-if: tuned, no noise", dataclasses.replace(sc.plant, diffusion=_no_noise)),
                            ("what-if: tuned, f_1 without cos x_2", dataclasses.replace(sc.plant, drift=_drift_without_cos))):
            out[name] = _row(C.simulate(dataclasses.replace(sc, plant=plant), tuned, **kw), None)
    print(f"paper example 1, {args.paths} paths of {args.horizon:g} s, seed {args.seed}, t >= T/2 "
          f"({time.perf_counter() - t0:.0f} s)")
    print(f"{'design':38s} {'mean e':>8s} {'sd e':>7s} {'rms_e_late':>10s} {'bias²/ms':>8s} {'violating':>10s}")
    for name, r in out.items():
        print(f"{name:38s} {r['mean_e_late']:+8.4f} {r['sd_e_late']:7.4f} {r['rms_e_late']:10.4f} "
              f"{r['bias_share']:8.2f} {r['violations']:>5d}/{r['paths']}")
    payload = {"command": "python examples/tracking_bias.py " + " ".join(argv or []), "paths": args.paths,
               "seed": args.seed, "horizon": args.horizon, "rows": out}
    if args.json:
        args.json.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    return payload


if __name__ == "__main__":
    main()
