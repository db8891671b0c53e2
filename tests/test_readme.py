"""The README is short, its library example runs, and its headline table is the shipped result's.

`python tests/test_readme.py` prints the headline block as the README must carry it (rendered
from examples/results/paper_example_1_tuned.json), and docs/model.md's table of the tuned
controller structures, to paste after a new main run.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SHIPPED = ROOT / "examples" / "results" / "paper_example_1_tuned.json"
README_MAX_BYTES = 10_000
EXAMPLE_MAX_LINES = 20
COLUMNS = ("tuned", "paper", "random search", "start")  # those the run has (random search only with --random-search)


def python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.DOTALL)


def _bound(p: float) -> str:
    """0.98 -> '0.980'; 3.95e-4 -> '3.9e-4' (two significant figures, no padded exponent)."""
    if p >= 0.01:
        return f"{p:.3f}"
    mant, exp = f"{p:.1e}".split("e")
    return f"{mant}e{int(exp)}"


def _label(shipped: dict, name: str) -> str:
    if name == "random search":
        return f"random search ({len(shipped['random_search']['candidates'])})"
    if name == "start":
        return f"start ({shipped['start']['chosen']})"
    return name


def _gains_line(g: dict) -> str:
    def vec(v: list[float]) -> str:
        return "[" + ", ".join(f"{x:.3g}" for x in v) + "]"

    return (f"c = {vec(g['c'])}, a = {vec(g['a'])}, γ = {vec(g['gamma'])}, σ = {vec(g['sigma'])}, "
            f"ζ = {g['zeta']:.3g}, ζ_m = {g['zeta_m']:.3g}" + _kb_text(g.get("kb"), vec))


def _kb_text(kb: dict | None, vec) -> str:
    """The tuned barrier bounds kb_i(t) = offset_i + Σ_k amplitude_ik sin(ω_k t + φ_k), if any."""
    if kb is None:
        return ""
    amp = [a[0] if isinstance(a, list) and len(a) == 1 else a for a in kb["amplitude"]]
    return f"; barrier bounds kb offset = {vec(kb['offset'])}, amplitude = {vec(amp)} (ω as printed)"


def headline_table(shipped: dict) -> str:
    """The README's headline block: the held-out comparison of the shipped run, and its gains.

    Columns: tuned, paper, random search and start where the run has them, then the references
    (--reference NAME=FILE, e.g. a controller variant's shipped design) in the order given."""
    comp = shipped["comparison"]
    columns = [k for k in COLUMNS if k in comp] + [k for k in comp if k not in COLUMNS and k != "returned (start)"]
    reps = {k: shipped["comparison"][k]["verification"] for k in columns}
    first = reps["tuned"]
    level = first["level"]
    head = (f"| {first['paths']:,} held-out paths, {first['t_final']:g} s, dt = {first['dt']:g}, {first['dtype']} | "
            + " | ".join(_label(shipped, k) for k in columns) + " |")
    rows = [
        ("rms_e_late", lambda r: f"{r['metrics']['rms_e_late']:.3f}"),
        ("mean e / sd e, late", lambda r: f"{r['metrics']['mean_e_late']:+.3f} / {r['metrics']['sd_e_late']:.3f}"),
        ("max \\|e\\|", lambda r: f"{r['metrics']['max_abs_e']:.2f}"),
        ("violating paths", lambda r: f"{r['violations']:,} / {r['paths']:,}"),
        (f"{100 * first['confidence']:g} % upper bound", lambda r: _bound(r["upper"])),
        (f"verified (bound ≤ {level:g})", lambda r: "yes" if r["verified"] else "no"),
        ("P(a fresh re-run passes)", lambda r: f"{r['rerun_pass_probability']:.2f}"),
        ("rms u", lambda r: f"{r['metrics']['rms_u']:.1f}"),
    ]
    lines = [head, "|---|" + "---:|" * len(columns)]
    lines += ["| " + name + " | " + " | ".join(fmt(reps[k]) for k in columns) + " |" for name, fmt in rows]
    lines += ["", f"Tuned gains ({shipped['selected']}): {_gains_line(shipped['gains'])}."]
    return "\n".join(lines)


#: The tuned designs of example 1 that docs/model.md compares, by controller structure.
VARIANT_FILES = {
    "paper's structure": "paper_example_1_tuned.json",
    "integral action": "paper_example_1_integral_tuned.json",
    "weight-vector approximator": "paper_example_1_weight_vector_tuned.json",
    "disturbance observer": "paper_example_1_observer_tuned.json",
}


def _rerun(r: dict) -> float:
    """A report's P(a fresh re-run passes), from its counts where the report predates the field."""
    import cfc_torch

    if "rerun_pass_probability" in r:
        return r["rerun_pass_probability"]
    return cfc_torch.pass_probability(r["violations"], r["paths"], r["paths"], r["level"], r["confidence"])


def variant_table() -> str:
    """docs/model.md's table of the tuned controller structures, each from its shipped run's verification."""
    lines = ["| structure (shipped file) | rms_e_late | mean e / sd e, late | violating paths | 95 % upper bound "
             "| P(a fresh re-run passes) | rms u |", "|---|---:|---:|---:|---:|---:|---:|"]
    for name, file in VARIANT_FILES.items():
        r = json.loads((ROOT / "examples" / "results" / file).read_text(encoding="utf-8"))["verification"]
        m = r["metrics"]
        lines.append(f"| {name} (`{file}`) | {m['rms_e_late']:.3f} | {m['mean_e_late']:+.3f} / {m['sd_e_late']:.3f} "
                     f"| {r['violations']:,} / {r['paths']:,} | {_bound(r['upper'])} | {_rerun(r):.2f} "
                     f"| {m['rms_u']:.1f} |")
    return "\n".join(lines)


BIAS_JSON = ROOT / "docs" / "figures" / "tracking_bias.json"


def bias_table() -> str:
    """docs/model.md's table of the late tracking error's bias, from examples/tracking_bias.py's JSON."""
    data = json.loads(BIAS_JSON.read_text(encoding="utf-8"))
    lines = [f"| design ({data['paths']:,} paths, seed {data['seed']}) | mean e | sd e | rms_e_late | bias² / mean square "
             "| violating |", "|---|---:|---:|---:|---:|---:|"]
    for name, r in data["rows"].items():
        lines.append(f"| {name} | {r['mean_e_late']:+.3f} | {r['sd_e_late']:.3f} | {r['rms_e_late']:.3f} "
                     f"| {r['bias_share']:.2f} | {r['violations']:,} / {r['paths']:,} |")
    return "\n".join(lines)


def test_model_doc_bias_table_is_the_measured_one():
    block = bias_table()
    assert block in (ROOT / "docs" / "model.md").read_text(encoding="utf-8"), (
        "docs/model.md's bias table differs from docs/figures/tracking_bias.json; paste the output of "
        "`python tests/test_readme.py`:\n" + block)


def test_model_doc_variant_table_is_the_shipped_results():
    block = variant_table()
    assert block in (ROOT / "docs" / "model.md").read_text(encoding="utf-8"), (
        "docs/model.md's table of controller structures differs from the shipped results; paste the output of "
        "`python tests/test_readme.py`:\n" + block)


def test_readme_is_at_most_10000_bytes():
    size = len(README.read_bytes())
    assert size <= README_MAX_BYTES, f"README.md is {size} bytes; keep it <= {README_MAX_BYTES} (details go to docs/)"


def test_readme_library_example_runs():
    blocks = python_blocks(README.read_text(encoding="utf-8"))
    assert len(blocks) == 1, "the README has one library example; tests shrink its sizes below"
    code = blocks[0]
    lines = code.rstrip("\n").splitlines()
    assert len(lines) <= EXAMPLE_MAX_LINES, f"the README's example has {len(lines)} lines; keep <= {EXAMPLE_MAX_LINES}"
    assert "n_paths=256" in code and "t_final=10.0" in code  # the sizes we shrink below
    code = code.replace("n_paths=256", "n_paths=8").replace("t_final=10.0", "t_final=0.5")
    ns: dict = {}
    exec(compile(code, str(README), "exec"), ns)  # noqa: S102 - the README example is the code under test
    m = ns["res"].metrics()
    assert m["paths"] == 8 and m["failed_fraction"] == 0.0
    assert 0.0 < m["rms_e"] < 0.5
    assert ns["res"].x.shape == (51, 8, 2)  # rows 0, 10, ..., 500 (record_every=10)


def test_readme_headline_table_is_the_shipped_result():
    shipped = json.loads(SHIPPED.read_text(encoding="utf-8"))
    block = headline_table(shipped)
    assert block in README.read_text(encoding="utf-8"), (
        "the README's headline table differs from examples/results/paper_example_1_tuned.json; paste the output of "
        "`python tests/test_readme.py`:\n" + block)


def test_headline_table_renders_every_column_from_its_own_report():
    # Renderer check on a doctored copy: a changed figure in one column shows up in that column only.
    shipped = json.loads(SHIPPED.read_text(encoding="utf-8"))
    shipped["comparison"]["paper"]["verification"]["violations"] = 7
    shipped["comparison"]["start"]["verification"]["metrics"]["rms_u"] = 123.45
    shipped["comparison"]["tuned"]["verification"]["verified"] = False
    lines = [ln for ln in headline_table(shipped).splitlines() if ln.startswith("| ")]
    rows = {ln.split(" | ")[0]: ln.split(" | ")[1:] for ln in lines}
    assert rows["| violating paths"][1].startswith("7 / ")
    start = [k for k in COLUMNS if k in shipped["comparison"]].index("start")
    assert rows["| rms u"][start].rstrip(" |") == "123.5" and len(rows["| rms u"]) == len(shipped["comparison"])
    assert rows["| verified (bound ≤ 0.001)"][0] == "no"
    assert _bound(3.9526e-4) == "4.0e-4" and _bound(0.97984) == "0.980" and _bound(2.496e-4) == "2.5e-4"


def test_readme_main_command_is_what_main_sh_runs_and_what_made_the_shipped_result():
    text = README.read_text(encoding="utf-8")
    line = next(ln for ln in (ROOT / "scripts" / "main.sh").read_text().splitlines() if ln.startswith("args=("))
    args = re.findall(r'[^\s()"]+', line.split("=", 1)[1].replace('"$OUT"', ""))
    assert args[0] == "--preset" and "--out" in args
    cmd = "cfc-tune " + " ".join(a for a in args if a != "--out")
    assert cmd + " --out runs/paper-example-1" in text
    shipped = json.loads(SHIPPED.read_text(encoding="utf-8"))
    assert shipped["command"].startswith(cmd + " --out ")


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(md: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", md.read_text(encoding="utf-8"), flags=re.DOTALL)
    return {_anchor(h) for h in re.findall(r"^#+ (.+)$", text, flags=re.MULTILINE)}


def test_links_of_readme_and_docs_resolve():
    # Links into the repository point at files (and headings) that exist, except the docs
    # written on other branches.
    pending = {"docs/paper_comparison.md", "docs/sensitivity.md", "docs/scaling.md", "docs/tuners.md"}
    assert _anchor("The sampled loop's stability edge") == "the-sampled-loops-stability-edge"
    bad = []
    for md in [README, ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = re.sub(r"```.*?```", "", md.read_text(encoding="utf-8"), flags=re.DOTALL)
        for link in re.findall(r"\]\(([^)\s]+)\)", text):
            if "://" in link:
                continue
            path, _, frag = link.partition("#")
            target = (md.parent / path).resolve() if path else md
            rel = target.relative_to(ROOT).as_posix() if target.is_relative_to(ROOT) else str(target)
            if rel in pending:
                continue
            if not target.exists():
                bad.append(f"{md.name}: {link} (no such file)")
            elif frag and target.suffix == ".md" and frag not in _anchors(target):
                bad.append(f"{md.name}: {link} (no such heading)")
    assert not bad, "broken links: " + "; ".join(bad)


def _parsers():
    from tuning.cli.parsers import tune_parser, verify_parser

    return {"cfc-tune": tune_parser(), "cfc-verify": verify_parser()}


def test_cli_doc_lists_every_flag_with_its_help():
    # docs/cli.md is written from the parsers; a flag added or reworded there must reach the doc.
    import argparse

    doc = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    flat = re.sub(r"\s+", "", doc)
    missing = []
    for name, parser in _parsers().items():
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            for opt in action.option_strings or [action.dest]:
                if f"`{opt}" not in doc and f", {opt}`" not in doc:
                    missing.append(f"{name} {opt}")
            if action.help and re.sub(r"\s+", "", action.help) not in flat:
                missing.append(f"{name} {action.option_strings or action.dest}: help text {action.help!r}")
    assert not missing, "docs/cli.md lacks: " + "; ".join(missing)


def test_cli_doc_toml_example_parses():
    # The TOML example of docs/cli.md is a valid config (its plant file is examples/custom_plant.py).
    import sys

    from tuning.config import load_config, parse_config

    if sys.version_info >= (3, 11):
        import tomllib
    else:
        import tomli as tomllib
    doc = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    (example,) = re.findall(r"```toml\n(.*?)```", doc, flags=re.DOTALL)
    cfg = parse_config(tomllib.loads(example), where="docs/cli.md", base=ROOT / "examples")
    shipped = load_config(ROOT / "examples" / "custom_plant.toml")
    assert cfg.scenario.n == shipped.scenario.n == 2
    assert (cfg.tune, cfg.random_search, cfg.tuner, cfg.box) == (shipped.tune, shipped.random_search, shipped.tuner,
                                                                   shipped.box)


if __name__ == "__main__":
    print(headline_table(json.loads(SHIPPED.read_text(encoding="utf-8"))))
    print("\ndocs/model.md, the tuned controller structures:\n")
    print(variant_table())
    print("\ndocs/model.md, the bias of the paper's structure:\n")
    print(bias_table())
