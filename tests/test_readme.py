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
