"""The README's library example runs (at a smaller size) and gives sane metrics."""

from __future__ import annotations

from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_library_example_runs():
    code = README.read_text().split("```python")[1].split("```")[0]
    assert "n_paths=256" in code and "t_final=10.0" in code  # the sizes we shrink below
    code = code.replace("n_paths=256", "n_paths=8").replace("t_final=10.0", "t_final=0.5")
    ns: dict = {}
    exec(compile(code, str(README), "exec"), ns)
    m = ns["res"].metrics()
    assert m["paths"] == 8 and m["failed_fraction"] == 0.0
    assert 0.0 < m["rms_e"] < 0.5
    assert ns["res"].x.shape == (51, 8, 2)  # rows 0, 10, ..., 500 (record_every=10)


def test_readme_main_command_is_what_main_sh_runs_and_what_made_the_shipped_result():
    import json
    import re

    root = README.parent
    text = README.read_text()
    line = next(ln for ln in (root / "scripts" / "main.sh").read_text().splitlines() if ln.startswith("args=("))
    args = re.findall(r'[^\s()"]+', line.split("=", 1)[1].replace('"$OUT"', ""))
    assert args[0] == "--preset" and "--out" in args
    cmd = "cfc-tune " + " ".join(a for a in args if a != "--out")
    assert cmd + " --out runs/paper-example-1" in text
    shipped = json.loads((root / "examples" / "results" / "paper_example_1_tuned.json").read_text())
    assert shipped["command"].startswith(cmd + " --out ")
