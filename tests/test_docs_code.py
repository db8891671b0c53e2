"""The docs' code runs as written, and the files they show are the shipped files.

- Every ```python block of README.md and docs/*.md runs: a page's blocks, in order, as one script in a
  fresh interpreter (`python -`, cwd the repository root, CFC_TORCH_NO_COMPILE=1, OMP_NUM_THREADS=1). A
  block may use the names of the page's earlier blocks and nothing else.
- Every ```toml block whose leading comment names a TOML file of the repository is that file.
- The tiny `cfc-tune` command of docs/cli.md runs as written and writes exactly the files that the
  page's table of output files lists.
- docs/cli.md lists every flag of `cfc-sensitivity` with its help (tests/test_readme.py does the same
  for cfc-tune and cfc-verify).
"""

from __future__ import annotations

import argparse
import fnmatch
import os
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
CLI_DOC = ROOT / "docs" / "cli.md"
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```[ \t]*$", flags=re.DOTALL | re.MULTILINE)
STDIN_LINE = re.compile(r'File "<stdin>", line (\d+)')
TOML_NAME = re.compile(r"[\w./-]+\.toml\b")

# Pages whose blocks take long as written; their test runs with -m slow.
SLOW_PAGES = {
    # The README's one example simulates 256 paths of 10 s eagerly (14-25 s on one core). Its sizes are the
    # README's to choose; tests/test_readme.py runs the same block shrunk in the fast suite.
    "README.md",
}


@dataclass(frozen=True)
class Block:
    lang: str
    code: str
    line: int  # line of the page where the code starts (after the opening fence)


def blocks(text: str, lang: str) -> list[Block]:
    """The fenced blocks of one language, in page order."""
    return [Block(m.group(1), m.group(2), text.count("\n", 0, m.start(2)) + 1)
            for m in FENCE.finditer(text) if m.group(1) == lang]


def rel(page: Path) -> str:
    return page.relative_to(ROOT).as_posix()


# ---------------------------------------------------------------------------- python blocks
def run_page(name: str, page_blocks: list[Block], timeout: float = 600.0) -> str | None:
    """Run the blocks as one script in a fresh interpreter; None if it exits 0, else what failed and why."""
    script, starts, at = [], [], 1  # starts: (line of the script, the block) where each block begins
    for b in page_blocks:
        starts.append((at, b))
        script.append(b.code if b.code.endswith("\n") else b.code + "\n")
        at += script[-1].count("\n")
    env = {**os.environ, "CFC_TORCH_NO_COMPILE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-"], input="".join(script), cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)
    if proc.returncode == 0:
        return None
    where = "a block"
    hit = STDIN_LINE.search(proc.stderr)  # the outermost frame of the script: the statement that failed
    if hit:
        line = int(hit.group(1))
        i, (first, b) = max((k, s) for k, s in enumerate(starts) if s[0] <= line)
        where = f"block {i + 1} of {len(page_blocks)} (page line {b.line + line - first})"
    return f"{name}: {where} fails, exit code {proc.returncode}:\n{proc.stderr[-4000:]}"


def _pages_with_python() -> list:
    params = []
    for page in PAGES:
        if blocks(page.read_text(encoding="utf-8"), "python"):
            marks = [pytest.mark.slow] if rel(page) in SLOW_PAGES else []
            params.append(pytest.param(page, id=rel(page), marks=marks))
    return params


def test_the_pages_with_code_are_found():
    found = {p.id for p in _pages_with_python()}
    assert {"README.md", "docs/guide.md"} <= found, found
    assert SLOW_PAGES <= found, "a page marked slow has no python block any more; drop it from SLOW_PAGES"


@pytest.mark.parametrize("page", _pages_with_python())
def test_python_blocks_of_the_page_run_in_order(page: Path):
    failure = run_page(rel(page), blocks(page.read_text(encoding="utf-8"), "python"))
    assert failure is None, failure


def test_a_failing_block_is_named():
    text = "text\n\n```python\nx = 1\n```\n\nmore\n\n```python\ny = x + 1\nz = undefined_name\n```\n"
    failure = run_page("page.md", blocks(text, "python"), timeout=60)
    assert failure is not None and "block 2 of 2 (page line 11)" in failure and "NameError" in failure
    assert run_page("page.md", blocks(text.replace("undefined_name", "y"), "python"), timeout=60) is None
    broken = run_page("page.md", blocks(text.replace("y = x + 1", "y = (x +"), "python"), timeout=60)
    assert broken is not None and "block 2 of 2" in broken and "SyntaxError" in broken


# ---------------------------------------------------------------------------- toml blocks
def claimed_files(code: str) -> list[str]:
    """TOML files of the repository that the block's leading comment names (the block claims to be them)."""
    head = []
    for ln in code.splitlines():
        if not ln.lstrip().startswith("#"):
            break
        head.append(ln)
    names = TOML_NAME.findall("\n".join(head))
    return [n for n in dict.fromkeys(names) if (ROOT / n).is_file() or n.startswith(("examples/", "tuning/configs/"))]


def toml_mismatch(code: str, name: str) -> str | None:
    """None if the block is the file (trailing whitespace and final blank lines aside), else the first difference."""
    path = ROOT / name
    if not path.is_file():
        return f"names {name}, which does not exist"
    want = [ln.rstrip() for ln in path.read_text(encoding="utf-8").rstrip().splitlines()]
    got = [ln.rstrip() for ln in code.rstrip().splitlines()]
    for i, (a, b) in enumerate(zip(got, want, strict=False)):
        if a != b:
            return f"differs from {name} at its line {i + 1}: the doc has {a!r}, the file {b!r}"
    if len(got) != len(want):
        return f"has {len(got)} lines, {name} has {len(want)}"
    return None


def test_toml_blocks_that_name_a_file_are_that_file():
    checked, bad = 0, []
    for page in PAGES:
        for b in blocks(page.read_text(encoding="utf-8"), "toml"):
            for name in claimed_files(b.code):
                checked += 1
                why = toml_mismatch(b.code, name)
                if why:
                    bad.append(f"{rel(page)}, block at line {b.line}: {why}")
    assert not bad, "TOML blocks that are not the files they name (show the file as shipped):\n" + "\n".join(bad)
    assert checked >= 1, "docs/cli.md shows examples/custom_plant.toml; no TOML block naming a file was found"


def test_toml_comparison_sees_a_changed_line():
    shipped = (ROOT / "examples" / "custom_plant.toml").read_text(encoding="utf-8")
    assert claimed_files(shipped) == ["examples/custom_plant.toml"]
    assert toml_mismatch(shipped + "\n\n", "examples/custom_plant.toml") is None
    changed = shipped.replace("paths = 3000", "paths = 300")
    assert "line" in (toml_mismatch(changed, "examples/custom_plant.toml") or "")
    assert toml_mismatch(shipped + "[baseline]\nrandom_search = 50\n", "examples/custom_plant.toml") is not None
    assert toml_mismatch(shipped, "examples/no_such_file.toml") is not None


# ---------------------------------------------------------------------------- docs/cli.md
def _indented_command(text: str, marker: str) -> str:
    """The indented command line of the page that contains marker, with its backslash continuations joined."""
    lines = text.splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith("    ") and marker in ln)
    cmd = lines[i].strip()
    while cmd.endswith("\\"):
        i += 1
        cmd = cmd[:-1].rstrip() + " " + lines[i].strip()
    return cmd.split(" #")[0].strip()


def _output_files(text: str) -> list[tuple[str, bool]]:
    """(file pattern, a figure that --no-plots leaves out) per row of the table under "## Output files of cfc-tune"."""
    section = text.split("## Output files of cfc-tune", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| `([^`]+)` \| (.*)\|$", section, flags=re.MULTILINE)
    return [(name, desc.startswith("unless `--no-plots`")) for name, desc in rows]


@pytest.mark.slow  # a whole cfc-tune run, eager: about 30 s on one core
def test_tiny_cfc_tune_command_runs_as_written_and_writes_the_listed_files(tmp_path):
    text = CLI_DOC.read_text(encoding="utf-8")
    argv = shlex.split(_indented_command(text, "--out runs/tiny"))
    assert argv[0] == "cfc-tune"
    exe = shutil.which("cfc-tune", path=os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]]))
    assert exe, "the console script cfc-tune is not installed (pip install -e .)"
    env = {**os.environ, "CFC_TORCH_NO_COMPILE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([exe, *argv[1:]], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 3, (f"docs/cli.md says the tiny run exits with 3, it exited with {proc.returncode}:\n"
                                  f"{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
    out = tmp_path / "runs" / "tiny"
    made = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    listed = _output_files(text)
    assert {"gains.json", "history.csv", "report.txt", "checkpoint.pt"} <= {n for n, _ in listed}
    unlisted = [f for f in made if not any(fnmatch.fnmatch(f, n) for n, _ in listed)]
    missing = [n for n, plots in listed if not plots and not any(fnmatch.fnmatch(f, n) for f in made)]
    assert not unlisted, f"cfc-tune writes files that docs/cli.md does not list: {unlisted}"
    assert not missing, f"docs/cli.md lists files that cfc-tune did not write: {missing} (it wrote {made})"


def test_output_table_parses():
    listed = dict(_output_files(CLI_DOC.read_text(encoding="utf-8")))
    assert listed.get("gains.json") is False and listed.get("trajectories.png") is True, listed


def test_cli_doc_lists_every_cfc_sensitivity_flag_with_its_help():
    from tuning.cli.parsers import sensitivity_parser as _parser

    doc = CLI_DOC.read_text(encoding="utf-8")
    section = doc.split("## cfc-sensitivity", 1)[1].split("\n## ", 1)[0]
    flat = re.sub(r"\s+", "", section)
    missing = []
    for action in _parser()._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        for opt in action.option_strings or [action.dest]:
            if f"`{opt}" not in section and f", {opt}`" not in section:
                missing.append(opt)
        if action.help and re.sub(r"\s+", "", action.help) not in flat:
            missing.append(f"{action.option_strings or action.dest}: help text {action.help!r}")
    assert not missing, "the cfc-sensitivity section of docs/cli.md lacks: " + "; ".join(missing)
