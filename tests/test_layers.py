"""Who may import whom (docs/architecture.md): cfc_torch imports no tuning module, and only
tuning/cli/ imports tuning.cli (the command line is the leaf; the tests may use its entry points)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path, root: Path = ROOT) -> list[str]:
    """The absolute names a file imports (relative imports resolved against its package under root)."""
    package = list(path.relative_to(root).with_suffix("").parts[:-1])
    names = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            module = ".".join([*base, *([node.module] if node.module else [])])
            names += [module] + [f"{module}.{alias.name}" for alias in node.names]
    return names


def _files(*folders: str) -> list[Path]:
    return sorted(p for folder in folders for p in (ROOT / folder).rglob("*.py"))


def test_the_resolver_sees_relative_and_absolute_imports(tmp_path):
    # The check below is only as good as _imports: it must see both spellings of an import of tuning.cli.
    (tmp_path / "tuning").mkdir()
    lib = tmp_path / "tuning" / "probe.py"
    lib.write_text("from .cli import tune_main\nimport tuning.cli.parsers\nfrom . import job\n")
    names = _imports(lib, tmp_path)
    assert "tuning.cli" in names and "tuning.cli.parsers" in names and "tuning.job" in names


def test_no_module_outside_tuning_cli_imports_it():
    cli = ROOT / "tuning" / "cli"
    files = [p for p in _files("tuning", "examples", "benchmarks", "scripts") if cli not in p.parents]
    assert len(files) > 20
    bad = [f"{p.relative_to(ROOT)}: {name}" for p in files for name in _imports(p)
           if name == "tuning.cli" or name.startswith("tuning.cli.")]
    assert not bad, "imports of the command line outside tuning/cli/: " + "; ".join(bad)


def test_cfc_torch_imports_no_tuning_module():
    bad = [f"{p.relative_to(ROOT)}: {name}" for p in _files("cfc_torch") for name in _imports(p)
           if name == "tuning" or name.startswith("tuning.")]
    assert not bad, "; ".join(bad)
