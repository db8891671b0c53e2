"""Packaging and the main script: the wheel ships the TOML configs, the licence and one version;
an installed wheel finds its configs with importlib.resources; scripts/main.sh asks cfc-tune for
the figures and prints the trajectories figure's path."""

from __future__ import annotations

import importlib.metadata
import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from email.parser import Parser
from pathlib import Path

import pytest

import cfc_torch
import tuning

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted(p.name for p in (ROOT / "tuning" / "configs").glob("*.toml"))


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a copy of the sources (the checkout gets no build/ folder)."""
    src = tmp_path_factory.mktemp("src")
    for name in ("cfc_torch", "tuning"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    out = tmp_path_factory.mktemp("dist")
    cmd = [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q", "-w", str(out)]
    if _setuptools_major() >= 77:  # pyproject's build requirement
        cmd.append("--no-build-isolation")  # the installed setuptools: no download, a few seconds
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    return next(out.glob("*.whl"))


def _setuptools_major() -> int:
    try:
        return int(importlib.metadata.version("setuptools").split(".")[0])
    except importlib.metadata.PackageNotFoundError:
        return 0


def _metadata(whl: Path):
    with zipfile.ZipFile(whl) as z:
        name = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        return Parser().parsestr(z.read(name).decode())


def test_the_wheel_ships_the_configs_and_the_licence(wheel):
    assert CONFIGS, "tuning/configs has no .toml file: nothing to check"
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        for cfg in CONFIGS:
            assert f"tuning/configs/{cfg}" in names, cfg
            assert z.read(f"tuning/configs/{cfg}") == (ROOT / "tuning" / "configs" / cfg).read_bytes()
        licence = [n for n in names if ".dist-info/" in n and n.rsplit("/", 1)[-1] == "LICENSE"]
        assert len(licence) == 1, names
        text = z.read(licence[0]).decode()
    assert text.startswith("MIT License") and "Copyright (c) the cfc-torch authors" in text
    assert _metadata(wheel)["License-Expression"] == "MIT"


def test_one_version_for_the_wheel_and_both_packages(wheel):
    assert _metadata(wheel)["Version"] == cfc_torch.__version__ == tuning.__version__


def test_the_extras(wheel):
    meta = _metadata(wheel)
    reqs = meta.get_all("Requires-Dist")

    def extra(name):
        return {r.split(";")[0].split(">")[0].split("[")[0].strip() for r in reqs if f'extra == "{name}"' in r}

    assert {"torchsde", "cma", "optuna"} <= extra("bench")
    assert {"ruff"} <= extra("dev") and ("cfc-torch" in extra("dev") or extra("test") <= extra("dev"))
    assert {"pytest", "scipy", "hypothesis"} <= extra("test")


def test_an_installed_wheel_finds_its_configs_with_importlib_resources(wheel, tmp_path):
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    code = textwrap.dedent(f"""
        import importlib.resources, tuning
        from tuning.config import load_config
        assert tuning.__file__.startswith({str(site)!r}), tuning.__file__
        names = sorted(p.name for p in (importlib.resources.files("tuning") / "configs").iterdir()
                       if p.name.endswith(".toml"))
        assert names == {CONFIGS!r}, names
        for name in names:
            with importlib.resources.as_file(importlib.resources.files("tuning") / "configs" / name) as path:
                cfg = load_config(path)
        print("ok", len(names))
    """)
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["ok", str(len(CONFIGS))]


def test_the_console_scripts_name_the_command_line_entry_points(wheel):
    import configparser
    import importlib

    with zipfile.ZipFile(wheel) as z:
        name = next(n for n in z.namelist() if n.endswith(".dist-info/entry_points.txt"))
        entry_points = configparser.ConfigParser()
        entry_points.read_string(z.read(name).decode())
        names = set(z.namelist())
    scripts = dict(entry_points["console_scripts"])
    assert set(scripts) == {"cfc-tune", "cfc-verify", "cfc-sensitivity"}, scripts
    for script, target in scripts.items():
        module, _, attr = target.partition(":")
        assert module.startswith("tuning.cli"), (script, target)  # the command line is tuning/cli/
        assert f"{module.replace('.', '/')}.py" in names or f"{module.replace('.', '/')}/__init__.py" in names
        assert callable(getattr(importlib.import_module(module), attr)), target


# ------------------------------------------------------------------------------ main.sh
def _main_sh(tmp_path, cfc_tune: str, old_figure: bool = False):
    """scripts/main.sh run from a copy whose set-up does nothing, with a stand-in cfc-tune on PATH."""
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    shutil.copy(ROOT / "scripts" / "main.sh", repo / "scripts" / "main.sh")
    (repo / "scripts" / "setup.sh").write_text("exit 0\n")
    if old_figure:  # from an earlier run
        (repo / "out").mkdir()
        (repo / "out" / "trajectories.png").write_bytes(b"")
        os.utime(repo / "out" / "trajectories.png", (1e9, 1e9))
    bindir = tmp_path / "bin"
    bindir.mkdir()
    stub = bindir / "cfc-tune"
    stub.write_text("#!/usr/bin/env bash\n" + cfc_tune)
    stub.chmod(0o755)
    env = {**os.environ, "PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}", "OUT": "out"}
    return repo, subprocess.run(["bash", "scripts/main.sh", "--seed", "3"], cwd=repo, env=env, capture_output=True,
                                text=True, timeout=60)


WRITES_FIGURES = """
echo "$@" > args.txt
while [ $# -gt 0 ]; do if [ "$1" = --out ]; then out=$2; fi; shift; done
touch "$out/trajectories.png" "$out/history.png"
"""


def test_main_sh_leaves_the_figures_on_and_prints_the_trajectories_path(tmp_path):
    repo, res = _main_sh(tmp_path, WRITES_FIGURES, old_figure=True)
    assert res.returncode == 0, res.stderr
    args = (repo / "args.txt").read_text().split()
    assert "--no-plots" not in args and "--reference" in args and args[-2:] == ["--seed", "3"] and args[args.index("--out") + 1] == "out"
    assert res.stdout.strip().splitlines()[-1] == "trajectories figure: out/trajectories.png"
    assert not list((repo / "out").glob(".started*"))


def test_main_sh_keeps_cfc_tunes_exit_code_and_names_no_stale_figure(tmp_path):
    repo, res = _main_sh(tmp_path, "exit 1\n", old_figure=True)
    assert res.returncode == 1 and "trajectories figure" not in res.stdout
    assert not list((repo / "out").glob(".started*"))
    repo, res = _main_sh(tmp_path / "again", WRITES_FIGURES + "exit 2\n")
    assert res.returncode == 2 and res.stdout.strip().splitlines()[-1] == "trajectories figure: out/trajectories.png"


@pytest.mark.slow  # runs pip install -e once (about 20 s)
def test_setup_sh_says_what_it_installs_and_skips_an_unchanged_install():
    # The second call finds the editable install of this checkout with the same pyproject.toml
    # and does nothing; what it did or skipped is said on stdout.
    first = subprocess.run(["bash", "scripts/setup.sh"], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr[-2000:]
    assert "setup:" in first.stdout
    again = subprocess.run(["bash", "scripts/setup.sh"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "nothing to do" in again.stdout and "pip install" not in again.stdout
