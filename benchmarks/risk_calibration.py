"""How well the tuner's in-loop risk estimate predicts the true violation rate (docs/risk_calibration.md).

For designs of paper example 1 whose rates span ~3e-5 to ~3e-3 (the shipped tuned design of the
paper's structure with c_1 scaled, and the integral-action variant at raised gains), this runs

- a ground truth: `--truth-paths` held-out paths of 30 s per design (default 100,000), counted;
- `--batches` independent check batches of `--check-paths` paths (default 10 of 3,000, the
  tuner's check size), keeping every path's worst constraint ratio
  W = max_i max_t max(|x_i|/kc_i, |ξ_i|/kb_i) (inf for a failed path),

and evaluates each tail estimator on each check batch: log10(estimate / truth), its median and
spread per design, and the figure of estimate against truth. Paths run in float32 with float64
re-runs near the bounds (tuning.screen), so every count is float64's. Designs of one controller
structure run as one population on the same noise. Batches go to JSON-lines ledgers under
--out (tuning.ledger): a killed or interrupted run continues where it stopped, with the same
numbers, when started again with the same arguments.

    python benchmarks/risk_calibration.py --out benchmarks/results/risk_calibration   # ~1.5 h on one core
    python benchmarks/risk_calibration.py --out ... --report-only                      # from the ledgers

Estimators (see `estimators`): peaks over threshold with an exponential tail (k = n/25,
benchmarks/rare_events.exponential_tail), the generalised Pareto tail with a fitted shape
(cfc_torch.tail_exceedance, censored maximum likelihood, k = n/25 and n/10), the plain
fraction k/n for reference, and importance sampling of the Wiener increments (benchmarks/rare_events.py:
a mean shift per 1 s window fitted by the cross-entropy method, in a defensive mixture with the
nominal noise), on as many paths per estimate as a check batch has.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import warnings
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

import cfc_torch as C  # noqa: E402
from cfc_torch.stats import tail_exceedance  # noqa: E402
import rare_events  # noqa: E402
from tuning.ledger import Ledger  # noqa: E402
from tuning.screen import simulate_screened, worst_ratio  # noqa: E402
from tuning.seeds import seed_for  # noqa: E402

RUN_SEED = 40  # owns cfc_torch noise seeds [40e6, 41e6): no shipped run uses them
#: The two base designs, pinned (tuned designs of example 1 in the paper's structure and with
#: integral action) so that the ledgers stay valid when the shipped results change.
DESIGNS = HERE / "data" / "risk_calibration_designs.json"


def designs() -> dict[str, tuple[C.Scenario, C.Gains]]:
    """name -> (scenario, gains): the paper's structure along c_1, and the integral-action variant (from DESIGNS)."""
    ex1 = C.presets.paper_example_1()
    pinned = json.loads(DESIGNS.read_text())
    tuned = C.Design.from_dict(pinned["paper structure"]).gains
    out = {}
    for f in (0.8, 0.95, 1.05, 1.15, 1.25, 1.35):
        c = tuned.c.clone()
        c[0] *= f
        out[f"paper structure, c_1 x {f:g}"] = (ex1, dataclasses.replace(tuned, c=c))
    integral = C.Design.from_dict(pinned["integral action"])
    sc_i = integral.scenario(ex1)
    for f in (1.3, 1.45):
        c = integral.gains.c.clone()
        c[0] *= f
        out[f"integral action, c_1 x {f:g}"] = (sc_i, dataclasses.replace(integral.gains, c=c))
    return out


#: The controller structures' group tags (ledger file names `<role>-<tag>.jsonl`).
STRUCTURES = frozenset({"paper", "integral"})


def groups(ds: dict[str, tuple[C.Scenario, C.Gains]]) -> list[list[str]]:
    """Design names grouped by controller structure (one population each)."""
    out: dict[object, list[str]] = {}
    for name, (sc, _) in ds.items():
        out.setdefault(sc.options.variant, []).append(name)
    return list(out.values())


def _batch(ds, names, seed: int, paths: int, keep_ratios: bool) -> dict:
    sc = ds[names[0]][0]
    pop = C.Gains.stack([ds[n][1] for n in names])
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", C.ScenarioWarning)
        res, rerun = simulate_screened(sc, pop, paths=paths, seed=seed, t_final=sc.t_final, dt=sc.dt, compile=True)
    W = torch.where(res.failed, torch.full_like(worst_ratio(res), math.inf), worst_ratio(res))
    out = {}
    for p, name in enumerate(names):
        rec = {"k": int(res.violated[p].sum()), "failed": int(res.failed[p].sum()), "n": paths}
        if keep_ratios:
            rec["W"] = sorted((float(v) for v in W[p]), reverse=True)[: max(600, rec["k"] + 1)]
        out[name] = rec
    return {"rerun_f64": rerun, "designs": out}


def run_role(ds, out: Path, role: str, batches: int, paths: int, keep_ratios: bool,
             simulate: bool = True, structures: frozenset[str] = STRUCTURES) -> dict[str, list[dict]]:
    """Simulate the role's batches the ledgers lack (unless not simulate; only for the groups
    named in `structures`), then read back up to `batches` of them: {design: [per-batch record]}."""
    per: dict[str, list[dict]] = {n: [] for n in ds}
    for names in groups(ds):
        tag = "integral" if ds[names[0]][0].options.variant is not None else "paper"
        simulate_group = simulate and tag in structures
        key = {"benchmark": "risk_calibration", "role": role, "designs": {n: ds[n][1].to_dict() for n in names},
               "variant": None if ds[names[0]][0].options.variant is None else ds[names[0]][0].options.variant.to_dict(),
               "paths": paths, "run_seed": RUN_SEED, "keep_ratios": keep_ratios, "torch": torch.__version__,
               "cfc_torch": C.__version__}
        path = out / f"{role}-{tag}.jsonl"
        if not simulate_group:  # read only (another process may be appending): complete lines, nothing truncated
            for rec in _read_complete(path, key)[:batches]:
                for n in names:
                    per[n].append(rec["designs"][n])
            continue
        book = Ledger.open(path, json.loads(json.dumps(key)))
        t0 = time.perf_counter()
        for j in range(len(book.records), batches):
            rec = _batch(ds, names, seed_for(RUN_SEED, "verify" if role == "truth" else "check", j), paths, keep_ratios)
            book.append({"batch": j, **rec})
            print(f"  {role} {tag}: batch {j + 1}/{batches} ({time.perf_counter() - t0:.0f} s)", flush=True)
        for rec in book.records[:batches]:
            for n in names:
                per[n].append(rec["designs"][n])
    return per


IS_WINDOW = 1000  # steps per shift window of the importance sampler (1 s)
IS_ALPHA = 0.1  # share of nominal paths in the defensive mixture (weights at most 1/α)
IS_CE_ITERATIONS = 3
IS_ELITE = 0.1  # the cross-entropy elite: the top share of paths by worst ratio (or every violating path)


def _is_batch(sc: C.Scenario, g: C.Gains, mu: torch.Tensor, seed: int, paths: int) -> tuple[torch.Tensor, ...]:
    """One batch drawn from the defensive mixture: (ε' (steps, M, r), log w (M,), W (M,), violated (M,))."""
    steps = round(sc.t_final / sc.dt)
    eps = C.make_noise(steps, paths, sc.plant.r, seed=seed)
    tilted = rare_events.shift(eps, mu, IS_WINDOW)
    nominal = torch.arange(paths) < round(IS_ALPHA * paths)
    eps_path = torch.where(nominal[None, :, None], eps, tilted)
    del eps, tilted
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", C.ScenarioWarning)
        res, _ = simulate_screened(sc, g, paths=paths, seed=None, t_final=sc.t_final, dt=sc.dt, compile=True,
                                   noise=eps_path)
    W = torch.where(res.failed, torch.full_like(worst_ratio(res), math.inf), worst_ratio(res))
    return eps_path, rare_events.mixture_log_weight(eps_path, mu, IS_WINDOW, IS_ALPHA), W, res.violated


def run_importance_sampling(ds, out: Path, batches: int, paths: int, simulate: bool = True) -> dict[str, list[dict]]:
    """Per design: the cross-entropy fit of the shift (IS_CE_ITERATIONS batches), then `batches`
    estimation batches; ledgered like the other roles. {design: [estimation batch record]}."""
    per: dict[str, list[dict]] = {}
    steps = round(next(iter(ds.values()))[0].t_final / next(iter(ds.values()))[0].dt)
    windows = math.ceil(steps / IS_WINDOW)
    for d_index, (name, (sc, g)) in enumerate(ds.items()):
        key = {"benchmark": "risk_calibration", "role": "importance sampling", "design": name, "gains": g.to_dict(),
               "variant": None if sc.options.variant is None else sc.options.variant.to_dict(), "paths": paths,
               "window": IS_WINDOW, "alpha": IS_ALPHA, "ce_iterations": IS_CE_ITERATIONS, "elite": IS_ELITE,
               "run_seed": RUN_SEED, "torch": torch.__version__, "cfc_torch": C.__version__}
        path = out / f"is-{d_index}.jsonl"
        total = IS_CE_ITERATIONS + batches
        if not simulate:  # read only (another process may be appending)
            per[name] = _read_complete(path, key)[IS_CE_ITERATIONS:total]
            continue
        book = Ledger.open(path, json.loads(json.dumps(key)))
        t0 = time.perf_counter()
        for j in range(len(book.records), total):
            mu = torch.zeros(windows, sc.plant.r, dtype=torch.float64) if j == 0 else \
                torch.tensor(book.records[min(j, IS_CE_ITERATIONS) - 1]["mu"], dtype=torch.float64)
            eps_path, log_w, W, hit = _is_batch(sc, g, mu, seed_for(RUN_SEED, "check", 1000 + 100 * d_index + j), paths)
            est, se = rare_events.is_estimate(log_w, hit)
            rec = {"batch": j, "estimate": est, "stderr": se, "hits": int(hit.sum()), "n": paths}
            if j < IS_CE_ITERATIONS:  # a cross-entropy step: elites above a level that rises to the bound
                level = min(1.0, float(torch.quantile(torch.where(torch.isfinite(W), W, torch.full_like(W, 1e9)),
                                                      1.0 - IS_ELITE)))
                rec["level"] = level
                rec["mu"] = rare_events.ce_update(eps_path, log_w, W >= level, IS_WINDOW).tolist()
            book.append(rec)
            print(f"  importance sampling {name}: batch {j + 1}/{total} estimate {est:.3g} ± {se:.2g} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
        per[name] = [r for r in book.records[IS_CE_ITERATIONS:IS_CE_ITERATIONS + batches]]
    return per


def _read_complete(path: Path, key: dict) -> list[dict]:
    """The batch records of a ledger file, read without writing to it (a torn last line is skipped)."""
    if not path.exists():
        return []
    lines = path.read_bytes().split(b"\n")[:-1]
    header = json.loads(lines[0]) if lines else {}
    if header.get("key") != json.loads(json.dumps(key)):
        raise SystemExit(f"{path} belongs to other settings; give another --out")
    return [json.loads(line) for line in lines[1:]]


def estimators(W: list[float], n: int) -> dict[str, float]:
    """Each estimator's P(W >= 1) from one check batch's largest worst ratios (sorted, largest first)."""
    k25 = max(10, n // 25)
    return {
        "exponential POT, k = n/25": rare_events.exponential_tail(W[: max(k25 + 1, sum(v >= 1 for v in W))], n, k=k25),
        **{f"GPD fitted shape, k = n/{d}": tail_exceedance(W, n, k=max(10, n // d)) for d in GPD_DIVISORS},
        "plain fraction": sum(v >= 1 for v in W) / n,
    }


#: The generalised Pareto estimator's exceedances k = n/d measured against each other.
GPD_DIVISORS = (25, 20, 15, 10)


def pool_checks(records: list[dict], size: int) -> list[dict]:
    """Consecutive groups of `size` check batches merged into one check of their paths together
    (the remainder dropped): the counts add up and the kept largest ratios are merged. Each batch
    keeps its 600 largest W, so the merged list is the pooled batch's exact top n/10 only while no
    batch has all its kept ratios above the pooled (n/10 + 1)-th largest: checked, a SystemExit if not."""
    pooled = []
    for g in range(0, len(records) - size + 1, size):
        group = records[g:g + size]
        n = sum(r["n"] for r in group)
        W = sorted((w for r in group for w in r["W"]), reverse=True)
        cut = W[min(n // 10, len(W) - 1)]
        if any(r["W"][-1] > cut for r in group):
            raise SystemExit(f"--pool {size}: the kept ratios do not reach the pooled top n/10 of batches {g}..{g + size - 1}")
        pooled.append({"k": sum(r["k"] for r in group), "failed": sum(r["failed"] for r in group), "n": n, "W": W})
    return pooled


def report(ds, truth: dict[str, list[dict]], checks: dict[str, list[dict]],
           sampled: dict[str, list[dict]] | None = None) -> dict:
    rows = {}
    for name in ds:
        k = sum(r["k"] for r in truth[name])
        n = sum(r["n"] for r in truth[name])
        if n == 0:  # no ground-truth batch in the ledgers yet
            continue
        rate = k / n
        lo = 0.0 if k == 0 else _beta_ppf(0.025, k, n - k + 1)
        hi = _beta_ppf(0.975, k + 1, n - k)
        per_est: dict[str, list[float]] = {}
        for rec in checks[name]:
            for est, val in estimators(rec["W"], rec["n"]).items():
                per_est.setdefault(est, []).append(val)
        if sampled and sampled.get(name):
            per_est[f"importance sampling (CE shift, α = {IS_ALPHA:g})"] = [r["estimate"] for r in sampled[name]]
        summary = {}
        for est, vals in per_est.items():
            logs = sorted(math.log10(max(v, 1e-12) / rate) if rate > 0 else math.nan for v in vals)
            summary[est] = {"estimates": vals, "median_log10_ratio": _median(logs),
                            "sd_log10_ratio": _sd(logs),
                            "spread_log10_ratio": [logs[len(logs) // 10], logs[-1 - len(logs) // 10]],
                            "median_ratio": 10 ** _median(logs)}
        rows[name] = {"truth": {"violations": k, "paths": n, "rate": rate, "ci95": [lo, hi]},
                      "check_batches": len(checks[name]), "check_paths": checks[name][0]["n"], "estimators": summary}
    return rows


def _sd(xs: list[float]) -> float:
    """Standard deviation (divisor len - 1) of the finite values, NaN with fewer than two."""
    xs = [x for x in xs if math.isfinite(x)]
    if len(xs) < 2:
        return math.nan
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def _median(xs: list[float]) -> float:
    xs = sorted(xs)
    m = len(xs) // 2
    return xs[m] if len(xs) % 2 else 0.5 * (xs[m - 1] + xs[m])


def _beta_ppf(q: float, a: float, b: float) -> float:
    """The q-quantile of Beta(a, b) by bisection on its CDF (regularised incomplete beta by a continued fraction)."""
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _betainc(a, b, mid) < q:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _betainc(a: float, b: float, x: float) -> float:
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lbt = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1) / (a + b + 2):
        return math.exp(lbt) * _cf(a, b, x) / a
    return 1.0 - math.exp(lbt) * _cf(b, a, 1 - x) / b


def _cf(a: float, b: float, x: float) -> float:
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 500):
        for num in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                    -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 1e-14:
            break
    return h


def plot(rows: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    names = list(dict.fromkeys(e for r in rows.values() for e in r["estimators"]))  # IS covers only some designs
    markers = dict(zip(names, "os^vxd"))
    for e, mk in markers.items():
        xs, ys, lo, hi = [], [], [], []
        for r in rows.values():
            rate = r["truth"]["rate"]
            if rate <= 0 or e not in r["estimators"]:
                continue
            vals = sorted(max(v, 1e-8) for v in r["estimators"][e]["estimates"])
            xs.append(rate)
            ys.append(vals[len(vals) // 2])
            lo.append(vals[len(vals) // 10])
            hi.append(vals[-1 - len(vals) // 10])
        ax.errorbar(xs, ys, yerr=[[y - a for y, a in zip(ys, lo)], [b - y for y, b in zip(ys, hi)]], fmt=mk,
                    label=e, capsize=3, alpha=0.8)
    t = [1e-5, 1e-2]
    ax.plot(t, t, "k-", lw=0.8, label="estimate = truth")
    ax.fill_between(t, [v / 1.5 for v in t], [v * 1.5 for v in t], color="0.85", label="within x 1.5")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("true violation rate (ground truth, held-out paths)")
    ax.set_ylabel("estimate from one check batch (median, 10-90 % over batches)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for the ledgers, results.json and the figure")
    ap.add_argument("--truth-paths", type=int, default=100_000)
    ap.add_argument("--batches", type=int, default=10, help="check batches per design")
    ap.add_argument("--check-paths", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=1000, help="paths per simulate call of the ground truth")
    ap.add_argument("--report-only", action="store_true", help="no simulation: report the ledgers' batches")
    ap.add_argument("--no-importance-sampling", action="store_true", help="leave the importance sampler out")
    ap.add_argument("--roles", default="check,truth,is", help="which batches to simulate (the others are read from "
                    "the ledgers): check, truth, is (importance sampling); two processes can split them")
    ap.add_argument("--structures", default="paper,integral",
                    help="whose check and truth batches to simulate (the others are read): paper, integral")
    ap.add_argument("--pool", type=int, default=None, metavar="G",
                    help="with --report-only: estimates on G consecutive check batches pooled into one check of G x "
                         "--check-paths paths, written to results-pool-G.json (no figure)")
    args = ap.parse_args(argv)
    if args.pool is not None and not (args.report_only and args.pool >= 2):
        ap.error(f"--pool {args.pool}: give --report-only and a group size of at least 2")
    structures = frozenset(args.structures.split(","))
    if not structures <= STRUCTURES:
        ap.error(f"--structures {args.structures!r}: each must be one of {', '.join(sorted(STRUCTURES))}")
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    ds = designs()
    t0 = time.perf_counter()
    nb = math.ceil(args.truth_paths / args.batch)
    roles = set() if args.report_only else set(args.roles.split(","))
    checks = run_role(ds, args.out, "check", args.batches, args.check_paths, keep_ratios=True, simulate="check" in roles,
                      structures=structures)
    truth = run_role(ds, args.out, "truth", nb, args.batch, keep_ratios=False, simulate="truth" in roles,
                     structures=structures)
    sampled = None if args.no_importance_sampling else run_importance_sampling(ds, args.out, args.batches,
                                                                              args.check_paths, simulate="is" in roles)
    if args.pool:
        checks = {name: pool_checks(recs, args.pool) for name, recs in checks.items()}
        sampled = None
    rows = report(ds, truth, checks, sampled)
    for name, r in rows.items():
        t = r["truth"]
        print(f"{name:34s} truth {t['violations']}/{t['paths']} = {t['rate']:.2e}")
        for est, e in r["estimators"].items():
            print(f"    {est:30s} median x {e['median_ratio']:.2f}, log10 spread {e['spread_log10_ratio'][0]:+.2f} .. "
                  f"{e['spread_log10_ratio'][1]:+.2f}")
    payload = {"command": "python benchmarks/risk_calibration.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               "truth_paths": args.truth_paths, "check_batches": args.batches, "check_paths": args.check_paths,
               "run_seed": RUN_SEED, "wall_s": time.perf_counter() - t0, "designs": rows}
    if args.pool:
        payload["pooled_batches"] = args.pool
        (args.out / f"results-pool-{args.pool}.json").write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
        return payload
    (args.out / "results.json").write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    plot(rows, args.out / "calibration.png")
    return payload


if __name__ == "__main__":
    main()
