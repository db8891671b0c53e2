"""The paper's comparison (section V.A), measured: command filter and error compensation.

The paper claims its second-order fast command filter (13) with error compensation tracks
better than first-order filtered backstepping without compensation signals (Hu and Liu, its
ref. [21]). On the same held-out noise and the same gains this runs the designs

    levant      the paper's design: Levant filter (13), explicit Euler, with compensation r_i
    first-order first-order filter τ ẇ_i = α_{i-1} - w_i (τ = --tau) with r_i ≡ 0
                (ControllerOptions(compensation=False); r starts at 0 instead of table II's 0.1)
    implicit    the implicit (backward-Euler) Levant filter, with compensation

and, to tell the two ingredients apart,

    first-order-comp    first-order filter with compensation
    levant-no-comp      Levant filter (13) with r_i ≡ 0

each for the paper gains, for a second design (default: the shipped tuned gains of example 1,
tuned for the paper's design) and, where a variant has them, for gains tuned for that variant
(`--variant-gains VARIANT=FILE`; default for example 1: the shipped designs tuned by cfc-tune on
tuning/configs/paper_example_1_first_order.toml and ..._implicit.toml, and for levant the paper's
design tuned with the same settings: the table "gains tuned for each variant"), and tabulates rms_e_late, max |e|, the
mean over paths of the per-path peak |e|, violating paths with their one-sided 95 %
Clopper-Pearson upper bound, rms u, and the paired difference of rms_e_late against the paper's
design, with 95 % intervals over paths (t intervals on means of per-path integrals, through
sqrt for the rms values; the difference by the delta method on paired paths).

    python examples/filter_comparison.py --plot --out docs/figures   # 1,000 paths of 30 s (~12 min, one core)
    python examples/filter_comparison.py --paths 8 --horizon 1 --no-compile --out runs/cmp-tiny
    python examples/filter_comparison.py --variants first-order --tau 0.05 --paths 200   # τ of the first-order filter

Writes OUT/comparison.json and OUT/comparison.md (the tables), and with --plot
OUT/comparison_e.png (tracking-error bands of the designs over the first batch; a path that
crosses its barrier is drawn until it fails).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import torch

import cfc_torch
from tuning.job import load_gains_file
from tuning.io import atomic_write_text, write_json
from tuning.seeds import seed_for
from tuning.sensitivity import student_t_quantile

HERE = Path(__file__).resolve().parent
TUNED = HERE / "results" / "paper_example_1_tail_level_2e-4.json"  # the design docs/paper_comparison.md measures
#: gains tuned for a variant of example 1 (cfc-tune on tuning/configs/paper_example_1_<variant>.toml)
#: (levant: the paper's design tuned with the same settings as the variants)
VARIANT_TUNED = {"levant": HERE / "results" / "paper_example_1_levant_tuned.json",
                 "first-order": HERE / "results" / "paper_example_1_first_order_tuned.json",
                 "implicit": HERE / "results" / "paper_example_1_implicit_tuned.json"}
OWN = "own"  # the label of the gains tuned for each variant (levant's: its --variant-gains, else --gains)
SEED_INDEX = 80_000  # batches use seed_for(seed, "verify", 80_000 + j): held out, apart from verification's
VARIANTS = {
    "levant": "second-order Levant filter + compensation (paper)",
    "first-order": "first-order filter, no compensation (r = 0)",
    "implicit": "implicit Levant filter + compensation",
    "first-order-comp": "first-order filter + compensation",
    "levant-no-comp": "second-order Levant filter, no compensation (r = 0)",
}
COLUMNS = ("int_e2_late", "int_u2", "max_abs_e", "violated", "failed", "t_failed", "t_violated", "peak_x", "peak_xi")


#: variant -> (command filter, compensation)
SPECS = {"levant": ("levant", True), "first-order": ("first-order", False), "implicit": ("implicit", True),
         "first-order-comp": ("first-order", True), "levant-no-comp": ("levant", False)}


def variant_scenario(base: cfc_torch.Scenario, name: str, tau: float) -> cfc_torch.Scenario:
    """The base scenario with the command filter and compensation of one variant (see VARIANTS)."""
    if name not in SPECS:
        raise ValueError(f"variant {name!r}; choose from {', '.join(VARIANTS)}")
    kind, compensation = SPECS[name]
    filters = {"levant": cfc_torch.LevantFilter, "implicit": cfc_torch.ImplicitLevantFilter,
               "first-order": lambda: cfc_torch.FirstOrderFilter(tau=tau)}
    return base.with_controller(command_filter=filters[kind](),
                                options=dataclasses.replace(base.options, compensation=compensation))


def run(scenarios: dict[str, cfc_torch.Scenario], designs: dict[str, list[cfc_torch.Gains]], *, paths: int,
        batch: int, seed: int, compile: bool, record_every: int | None = None,
        progress=None) -> tuple[dict, dict, list[int]]:
    """Per-path summaries of every (variant, design) on the same noise.

    designs[variant] are the D_v designs run on that variant (one population per variant).

    Returns:
        {variant: {column: tensor (D_v, paths[, n])}} for COLUMNS, the recorded first batch
        {variant: (t, e (T', D_v, M))} when record_every is given, and the noise seeds.
    """
    pops = {v: cfc_torch.Gains.stack(designs[v], kb_default=sc.kb) for v, sc in scenarios.items()}
    parts = {v: {c: [] for c in COLUMNS} for v in scenarios}
    traces, seeds = {}, []
    n_batches = (paths + batch - 1) // batch
    for j in range(n_batches):
        m = min(batch, paths - j * batch)
        seeds.append(seed_for(seed, "verify", SEED_INDEX + j))
        for v, sc in scenarios.items():
            rec = record_every if (j == 0 and record_every) else None
            with torch.no_grad():
                res = cfc_torch.simulate(sc, pops[v], n_paths=m, seed=seeds[-1], record_every=rec, compile=compile)
            for c in COLUMNS:
                parts[v][c].append(getattr(res, c))
            if rec:
                e = res.x[..., 0] - res.w[..., 0]  # (T', D, M)
                gone = res.t[:, None, None] > res.t_failed[None]  # a failed path is frozen: not drawn after
                traces[v] = (res.t.numpy(), torch.where(gone, torch.nan, e).to(torch.float32).numpy())
            if progress is not None:
                progress(v, j + 1, n_batches)
    T, Tl = res.steps * res.dt, res.late_duration
    out = {v: {c: torch.cat(p[c], dim=1) for c in COLUMNS} for v, p in parts.items()}  # paths: dim 1
    for cols in out.values():
        cols["e2_late_rate"] = cols.pop("int_e2_late") / Tl  # per-path mean square over [T/2, T]
        cols["u2_rate"] = cols.pop("int_u2") / T
    return out, traces, seeds


def _mean_ci(x: torch.Tensor, confidence: float = 0.95) -> tuple[float, float, float]:
    """Mean of x (n,) with its t interval over paths (NaN interval for n < 2)."""
    n = x.numel()
    mean = float(x.mean()) if n else math.nan
    if n < 2:
        return mean, math.nan, math.nan
    half = student_t_quantile(0.5 + confidence / 2, n - 1) * float(x.std(unbiased=True)) / math.sqrt(n)
    return mean, mean - half, mean + half


def _rms_ci(rate: torch.Tensor) -> tuple[float, float, float]:
    """sqrt of the mean of per-path mean squares, with the t interval of the mean through sqrt."""
    m, lo, hi = _mean_ci(rate)
    return tuple(math.sqrt(max(v, 0.0)) if math.isfinite(v) else math.nan for v in (m, lo, hi))


def _paired_rms_diff(a: torch.Tensor, b: torch.Tensor, confidence: float = 0.95) -> tuple[float, float, float]:
    """rms(b) - rms(a) on paired paths, interval by the delta method: ψ_m = b_m/(2 rms_b) - a_m/(2 rms_a)."""
    n = a.numel()
    ra, rb = math.sqrt(float(a.mean())), math.sqrt(float(b.mean()))
    diff = rb - ra
    if n < 2 or ra == 0 or rb == 0:
        return diff, math.nan, math.nan
    psi = b / (2 * rb) - a / (2 * ra)
    half = student_t_quantile(0.5 + confidence / 2, n - 1) * float(psi.std(unbiased=True)) / math.sqrt(n)
    return diff, diff - half, diff + half


def _median(t: torch.Tensor) -> float | None:
    """Median of the finite entries (times of events that happened), None if none did."""
    t = t[torch.isfinite(t)]
    return float(t.median()) if t.numel() else None


def table_rows(data: dict, labels: dict[str, list[str]]) -> list[dict]:
    """One row per (design, variant): the metrics with intervals (paths that did not fail enter the rms).

    labels[variant][d] names design d of data[variant]; a label's rows are compared path by path
    with the levant row of the same label.
    """
    rows = []
    for design in dict.fromkeys(lab for labs in labels.values() for lab in labs):
        ref = data["levant"]["failed"], data["levant"]["e2_late_rate"]
        r = labels["levant"].index(design)
        for v, cols in data.items():
            if design not in labels[v]:
                continue
            d = labels[v].index(design)
            ok = ~cols["failed"][d]
            k, n = int(cols["violated"][d].sum()), cols["violated"].shape[-1]
            both = ok & ~ref[0][r]
            row = {
                "design": design, "variant": v, "description": VARIANTS[v], "paths": n, "tracked_paths": int(ok.sum()),
                "rms_e_late": _rms_ci(cols["e2_late_rate"][d][ok]),
                "rms_e_late_diff_vs_levant": _paired_rms_diff(ref[1][r][both], cols["e2_late_rate"][d][both]),
                "max_abs_e": float(cols["max_abs_e"][d].max()),
                "mean_peak_abs_e": _mean_ci(cols["max_abs_e"][d]),
                "violations": k, "violation_fraction": k / n,
                "violation_upper": cfc_torch.clopper_pearson_upper(k, n, 0.95),
                "failed": int((~ok).sum()),
                "rms_u": _rms_ci(cols["u2_rate"][d][ok]),
                # where and when: paths with |x_i| >= kc_i, and with |ξ_i| >= kb_i, per channel i
                "state_violations": (cols["peak_x"][d] >= 1.0).sum(0).tolist(),
                "barrier_crossings": (cols["peak_xi"][d] >= 1.0).sum(0).tolist(),
                # the median path's peak of |x_i| / kc_i over the run, per channel
                "peak_x_median": cols["peak_x"][d].median(0).values.tolist(),
                "first_violation_s_median": _median(cols["t_violated"][d]),
                "failure_s_median": _median(cols["t_failed"][d]),
            }
            rows.append({key: (list(val) if isinstance(val, tuple) else val) for key, val in row.items()})
    return rows


def _ci(v: list[float], fmt: str = ".4g") -> str:
    m, lo, hi = v
    if not math.isfinite(m):
        return "n/a"
    return f"{m:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]" if math.isfinite(lo) else f"{m:{fmt}}"


def _seconds(v: float | None) -> str:
    return "—" if v is None else f"{v:.3g} s"


def markdown(rows: list[dict], meta: dict) -> str:
    """The tables (one per design) as markdown."""
    out = []
    for design in dict.fromkeys(r["design"] for r in rows):
        title = "gains tuned for each variant" if design == OWN else f"{design} gains"
        out += [(f"**{title}** ({meta['paths']} paths of {meta['t_final']:g} s, the same noise in every row; "
                 f"first-order τ = {meta['tau']:g} s; 95 % intervals over paths)"), "",
                ("| design | rms_e_late | Δ rms_e_late vs paper's design | max \\|e\\| | mean peak \\|e\\| "
                 "| violating paths | 95 % upper bound | rms u | paths with \\|x_i\\| ≥ kc_i | paths with \\|ξ_i\\| ≥ kb_i "
                 "| median first violation |"),
                "|---|---|---|---:|---|---:|---:|---|---|---|---:|"]
        for r in rows:
            if r["design"] != design:
                continue
            diff = "—" if r["variant"] == "levant" else _ci(r["rms_e_late_diff_vs_levant"], "+.3g")
            fail = f" ({r['failed']} failed)" if r["failed"] else ""
            out.append(f"| {r['description']} | {_ci(r['rms_e_late'])} | {diff} | {r['max_abs_e']:.3g} "
                       f"| {_ci(r['mean_peak_abs_e'], '.3g')} | {r['violations']} / {r['paths']}{fail} "
                       f"| {r['violation_upper']:.3g} | {_ci(r['rms_u'], '.3g')} "
                       f"| {' / '.join(map(str, r['state_violations']))} | {' / '.join(map(str, r['barrier_crossings']))} "
                       f"| {_seconds(r['first_violation_s_median'])} |")
        out.append("")
    return "\n".join(out)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper-example-1", choices=sorted(cfc_torch.presets.PRESETS))
    p.add_argument("--gains", type=Path, default=TUNED, help="the second design (a gains JSON file)")
    p.add_argument("--label", default="tuned", help="its label in the tables (default 'tuned')")
    p.add_argument("--variant-gains", action="append", default=None, metavar="VARIANT=FILE",
                   help="gains tuned for a variant (repeatable), run on that variant as the 'own' design (levant's "
                        "defaults to --gains); default for paper-example-1: the shipped "
                        + ", ".join(p.name for p in VARIANT_TUNED.values()) + "; 'none': no such design")
    p.add_argument("--tau", type=float, default=0.02, help="time constant of the first-order filter (default 0.02 s)")
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"comma-separated subset of {', '.join(VARIANTS)} (default all; levant is always run)")
    p.add_argument("--paths", type=int, default=1000, help="paths per design (default 1000)")
    p.add_argument("--batch", type=int, default=500, help="paths per simulate call (default 500)")
    p.add_argument("--horizon", type=float, default=None, help="seconds (default: the scenario's, 30)")
    p.add_argument("--seed", type=int, default=0, help="run seed; the noise seeds derive from it")
    p.add_argument("--plot", action="store_true", help="also write comparison_e.png (first batch)")
    p.add_argument("--out", type=Path, default=Path("runs") / "filter-comparison")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                   help="simulate's fused path (default; --no-compile for tiny runs)")
    return p


def _variant_gains(args: argparse.Namespace, names: list[str]) -> dict[str, Path]:
    """--variant-gains as {variant: file}; ValueError on a bad entry."""
    if args.variant_gains is None:
        default = args.preset == "paper-example-1" and args.gains == TUNED
        return {v: f for v, f in VARIANT_TUNED.items() if default and v in names and f.is_file()}
    if args.variant_gains == ["none"]:
        return {}
    files = {}
    for item in args.variant_gains:
        v, sep, f = item.partition("=")
        if not sep or v not in names:
            raise ValueError(f"--variant-gains {item}: give VARIANT=FILE with VARIANT one of the variants run "
                             f"({', '.join(names)}), or 'none'")
        if not Path(f).is_file():
            raise ValueError(f"--variant-gains {item}: {f} does not exist; give a gains JSON file tuned for {v}")
        files[v] = Path(f)
    return files


def _setup(args: argparse.Namespace) -> tuple[dict[str, cfc_torch.Scenario], dict[str, list[cfc_torch.Gains]],
                                              dict[str, list[str]], dict[str, Path]]:
    """Scenarios of the variants, the designs run on each, their labels and the --variant-gains
    files; ValueError on bad input."""
    if not args.gains.is_file():
        raise ValueError(f"--gains {args.gains} does not exist; give a gains JSON file (e.g. a cfc-tune gains.json)")
    if args.paths < 2:
        raise ValueError(f"--paths {args.paths}; give at least 2 (the intervals are over paths)")
    if args.batch < 1:
        raise ValueError(f"--batch {args.batch}; give at least 1")
    if not args.tau > 0:
        raise ValueError(f"--tau {args.tau}; the first-order filter needs a time constant > 0 s")
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS]
    if bad:
        raise ValueError(f"--variants {args.variants}: unknown {bad}; choose from {', '.join(VARIANTS)}")
    names = [v for v in VARIANTS if v == "levant" or v in names]  # the reference of the differences
    own_files = _variant_gains(args, names)
    base = cfc_torch.presets.PRESETS[args.preset]()
    second = load_gains_file(args.gains, base.n).gains
    own = {v: load_gains_file(f, base.n).gains for v, f in own_files.items()}
    if args.horizon is not None:
        base = dataclasses.replace(base, t_final=args.horizon)
    if base.paper_gains is None:
        raise ValueError(f"--preset {args.preset} has no paper gains")
    for g in (second, *own.values()):
        g.broadcast(base.n, dtype=torch.float64, device="cpu")
    if own:
        own.setdefault("levant", second)
    designs = {v: [base.paper_gains, second] + ([own[v]] if v in own else []) for v in names}
    labels = {v: ["paper", args.label] + ([OWN] if v in own else []) for v in names}
    return {v: variant_scenario(base, v, args.tau) for v in names}, designs, labels, own_files


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    torch.set_num_threads(1)
    try:
        scenarios, designs, labels, own_files = _setup(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sc = scenarios["levant"]
    t0 = time.perf_counter()
    data, traces, seeds = run(scenarios, designs, paths=args.paths, batch=min(args.batch, args.paths), seed=args.seed,
                              compile=args.compile, record_every=20 if args.plot else None,
                              progress=lambda v, j, n: print(f"  {v}: batch {j}/{n}", file=sys.stderr))
    rows = table_rows(data, labels)
    meta = {"scenario": sc.name, "paths": args.paths, "t_final": sc.t_final, "dt": sc.dt, "tau": args.tau,
            "seeds": seeds, "gains_file": str(args.gains),
            "designs": {v: dict(zip(labels[v], [g.to_dict() for g in designs[v]], strict=True)) for v in scenarios},
            "variant_gains_files": {v: str(f) for v, f in own_files.items()},
            "variants": {v: VARIANTS[v] for v in scenarios}, "confidence": 0.95,
            "command": " ".join(["python", "examples/filter_comparison.py",
                                 *(argv if argv is not None else sys.argv[1:])])}
    md = markdown(rows, meta)
    print(md)
    args.out.mkdir(parents=True, exist_ok=True)
    meta["wall_s"] = round(time.perf_counter() - t0, 1)
    write_json(args.out / "comparison.json", {**meta, "rows": rows})
    atomic_write_text(args.out / "comparison.md", md)
    written = [args.out / "comparison.json", args.out / "comparison.md"]
    if args.plot:
        from tuning.plots import plot_comparison_errors

        t = traces["levant"][0]
        errors = {("gains tuned for each variant" if name == OWN else f"{name} gains"):
                  {v: traces[v][1][:, labels[v].index(name)] for v in scenarios if name in labels[v]}
                  for name in labels["levant"]}
        m = traces["levant"][1].shape[-1]
        plot_comparison_errors(t, errors, args.out / "comparison_e.png",
                               title=f"{sc.name}: tracking error, {m} paths of {sc.t_final:g} s, same noise "
                                     "(failed paths drawn until they fail)")
        written.append(args.out / "comparison_e.png")
    print("wrote " + ", ".join(map(str, written)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
