"""The README is short, its library example runs, and its headline table is the shipped result's.

`python tests/test_readme.py` prints the headline block as the README must carry it (rendered
from examples/results/paper_example_1_tuned.json), to paste after a new main run.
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
COLUMNS = ("tuned", "paper", "random search", "start")


def python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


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
            f"ζ = {g['zeta']:.3g}, ζ_m = {g['zeta_m']:.3g}")


def headline_table(shipped: dict) -> str:
    """The README's headline block: the held-out comparison of the shipped run, and its gains."""
    reps = {k: shipped["comparison"][k]["verification"] for k in COLUMNS}
    first = reps["tuned"]
    level = first["level"]
    head = (f"| {first['paths']:,} held-out paths, {first['t_final']:g} s, dt = {first['dt']:g}, {first['dtype']} | "
            + " | ".join(_label(shipped, k) for k in COLUMNS) + " |")
    rows = [
        ("rms_e / rms_e_late", lambda r: f"{r['metrics']['rms_e']:.3f} / {r['metrics']['rms_e_late']:.3f}"),
        ("max \\|e\\|", lambda r: f"{r['metrics']['max_abs_e']:.2f}"),
        ("violating paths", lambda r: f"{r['violations']:,} / {r['paths']:,}"),
        (f"{100 * first['confidence']:g} % upper bound", lambda r: _bound(r["upper"])),
        (f"verified (bound ≤ {level:g})", lambda r: "yes" if r["verified"] else "no"),
        ("rms u", lambda r: f"{r['metrics']['rms_u']:.1f}"),
    ]
    lines = [head, "|---|" + "---:|" * len(COLUMNS)]
    lines += ["| " + name + " | " + " | ".join(fmt(reps[k]) for k in COLUMNS) + " |" for name, fmt in rows]
    lines += ["", f"Tuned gains ({shipped['selected']}): {_gains_line(shipped['gains'])}."]
    return "\n".join(lines)


def test_readme_is_at_most_10000_bytes():
    size = len(README.read_bytes())
    assert size <= README_MAX_BYTES, f"README.md is {size} bytes; keep it <= {README_MAX_BYTES} (details go to docs/)"


def test_readme_library_example_runs():
    blocks = python_blocks(README.read_text(encoding="utf-8"))
    assert len(blocks) == 1, "the README has one library example; tests shrink its sizes below"
    code = blocks[0]
    lines = code.rstrip("\n").splitlines()
    assert len(lines) <= EXAMPLE_MAX_LINES, f"the README's example is {len(lines)} lines; keep it <= {EXAMPLE_MAX_LINES}"
    assert "n_paths=256" in code and "t_final=10.0" in code  # the sizes we shrink below
    code = code.replace("n_paths=256", "n_paths=8").replace("t_final=10.0", "t_final=0.5")
    ns: dict = {}
    exec(compile(code, str(README), "exec"), ns)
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
    rows = {ln.split(" | ")[0]: ln.split(" | ")[1:] for ln in headline_table(shipped).splitlines() if ln.startswith("| ")}
    assert rows["| violating paths"][1].startswith("7 / ")
    assert rows["| rms u"][3] == "123.5 |"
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


def test_readme_links_resolve():
    # Links into the repository point at files that exist, except the docs written on other branches.
    pending = {"docs/paper_comparison.md", "docs/sensitivity.md", "docs/scaling.md", "docs/tuners.md"}
    text = README.read_text(encoding="utf-8")
    targets = {t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text) if "://" not in t}
    missing = sorted(t for t in targets if t and not (ROOT / t).exists() and t not in pending)
    assert not missing, f"README links to missing files: {missing}"


if __name__ == "__main__":
    print(headline_table(json.loads(SHIPPED.read_text(encoding="utf-8"))))
