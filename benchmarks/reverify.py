"""Do the shipped claims survive a re-run? Independent held-out re-verifications of shipped designs.

For each design file, runs `cfc-verify FILE --preset paper-example-1 --paths N` (the command a
user re-runs) on `--repeats` run seeds that no shipped run uses (`--first-seed` onwards; each run
seed owns its own block of verify noise, tuning.seeds, so the repeats are independent of each
other and of the tuner's own verification), and reports how many pass, against the number the
design's own report predicts (its P(re-run passes) times the repeats).

Each re-verification writes its report to `--out/<design>/seed-<s>.json` (atomically, by
cfc-verify) and keeps a ledger of its finished batches beside it: a killed run continues where
it stopped when started again with the same arguments; finished seeds are not run again.

    python benchmarks/reverify.py --out benchmarks/results/reverify          # ~2 x 20 x 1.5 min, 2 cores
    python benchmarks/reverify.py --out benchmarks/results/reverify --report-only     # writes results.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = ROOT / "examples" / "results"
#: design name -> shipped file: the paper's structure (the main job) and the best controller variant
DESIGNS = {"paper structure": RESULTS / "paper_example_1_tuned.json",
           "integral action": RESULTS / "paper_example_1_integral_tuned.json"}


def _slug(name: str) -> str:
    return name.replace(" ", "-")


def run_one(path: Path, seed: int, out: Path, paths: int) -> dict:
    """One re-verification by cfc-verify; its JSON report (reused when it is already there)."""
    report = out / f"seed-{seed}.json"
    if not report.exists():
        out.mkdir(parents=True, exist_ok=True)
        cmd = ["cfc-verify", str(path), "--preset", "paper-example-1", "--paths", str(paths), "--seed", str(seed),
               "--json", str(report), "--ledger", str(out / f"seed-{seed}.ledger"), "--no-progress"]
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode
        if rc not in (0, 3):
            raise SystemExit(f"reverify: {' '.join(cmd)} ended with exit {rc}")
        print(f"  seed {seed}: exit {rc} in {time.perf_counter() - t0:.0f} s", flush=True)
    return json.loads(report.read_text())


def _verification(report: dict) -> dict:
    """The design's verification in a cfc-verify report (its one gains set)."""
    return report["reports"]["gains"]


def summary(name: str, path: Path, reports: list[dict]) -> dict:
    shipped = json.loads(path.read_text())["verification"]
    runs = [_verification(r) for r in reports]
    return {"design": name, "file": str(path.relative_to(ROOT)), "repeats": len(runs),
            "paths": runs[0]["paths"] if runs else None,
            "passed": sum(bool(r["verified"]) for r in runs),
            "violations": [int(r["violations"]) for r in runs],
            "violations_total": sum(int(r["violations"]) for r in runs),
            "paths_total": sum(int(r["paths"]) for r in runs),
            "shipped_violations": shipped["violations"], "shipped_paths": shipped["paths"],
            "predicted_pass_probability": shipped.get("rerun_pass_probability")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--paths", type=int, default=12000)
    ap.add_argument("--first-seed", type=int, default=101, help="run seed of the first repeat (default 101)")
    ap.add_argument("--designs", default=",".join(DESIGNS), help="which designs, comma-separated (default: all; "
                    "two processes can split the designs or the seeds)")
    ap.add_argument("--report-only", action="store_true", help="summarise the reports already under --out")
    args = ap.parse_args(argv)
    chosen = [d.strip() for d in args.designs.split(",")]
    unknown = [d for d in chosen if d not in DESIGNS]
    if unknown:
        ap.error(f"--designs {args.designs!r}: unknown {unknown}; choose from {sorted(DESIGNS)}")
    if args.repeats < 1 or args.paths < 1:
        ap.error(f"--repeats {args.repeats}, --paths {args.paths}: give positive integers")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    rows = []
    for name in chosen:
        path = DESIGNS[name]
        out = args.out / _slug(name)
        seeds = range(args.first_seed, args.first_seed + args.repeats)
        if args.report_only:
            reports = [json.loads((out / f"seed-{s}.json").read_text()) for s in seeds if (out / f"seed-{s}.json").exists()]
        else:
            print(f"{name}: {path.name}, {args.repeats} x {args.paths} paths", flush=True)
            reports = [run_one(path, s, out, args.paths) for s in seeds]
        rows.append(summary(name, path, reports))
    for r in rows:
        pred = r["predicted_pass_probability"]
        pred_s = "?" if pred is None else f"{pred * r['repeats']:.2f}"
        print(f"{r['design']}: {r['passed']}/{r['repeats']} re-verifications pass (predicted {pred_s}); "
              f"{r['violations_total']} of {r['paths_total']} paths violate; per run {r['violations']}")
    if args.report_only:
        (args.out / "results.json").write_text(json.dumps({"command": "python benchmarks/reverify.py " + " ".join(
            argv if argv is not None else sys.argv[1:]), "first_seed": args.first_seed, "designs": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
