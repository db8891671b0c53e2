"""The console scripts cfc-tune and cfc-verify: happy paths, bad input, Ctrl-C and --resume."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tuning import cli
from tuning import job as tuning_job
from tuning.cli import tune as tune_cli
from tuning.cli.parsers import as_request, tune_parser

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "examples" / "results" / "paper_gains_example_1.json"
TINY = ["--preset", "paper-example-1", "--iterations", "2", "--paths", "4", "--horizon", "0.2", "--check-every", "1",
        "--check-paths", "4", "--verify-paths", "8", "--verify-batch", "8", "--no-progress", "--no-compile",
        "--no-plots"]  # figures by default: test_tune_writes_the_figures_by_default


@pytest.fixture
def safe_gains(tmp_path):
    p = tmp_path / "safe.json"
    p.write_text(json.dumps({"c": [2.0] * 3, "a": [2.0] * 3, "gamma": [1.0] * 3, "sigma": [0.1] * 3, "zeta": 20.0}))
    return p


def _strip(history):
    return [{k: v for k, v in h.items() if k != "wall_s"} for h in history]


@pytest.mark.slow
def test_tune_happy_path(tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli.tune_main([*TINY, "--out", str(out)])
    assert rc == 3  # 8 held-out paths can never bound the violation probability by 1e-3
    printed = capsys.readouterr().out
    for row in ("rms_e", "rms_e_late", "max |e|", "violation fraction", "upper bound", "rms u", "paper", "tuned"):
        assert row in printed
    data = json.loads((out / "gains.json").read_text())
    for key in ("scenario", "gains", "verification", "history", "command", "seeds", "versions", "comparison"):
        assert key in data
    assert set(data["gains"]) == {"c", "a", "gamma", "sigma", "zeta", "zeta_m"}
    assert data["gains"]["zeta_m"] is not None
    assert data["verified"] is False and data["verification"]["paths"] == 8
    assert data["scenario"]["name"] == "paper-example-1" and data["command"].startswith("cfc-tune --preset")
    tune_lo, tune_hi = data["seeds"]["tune"]
    assert all(not (tune_lo <= s < tune_hi) for s in data["seeds"]["verify"])
    assert len(data["history"]) == 2
    csv = (out / "history.csv").read_text().splitlines()
    assert csv[0].startswith("iteration,") and len(csv) == 3
    assert "paper" in (out / "report.txt").read_text()
    # a cfc-tune output file is a valid cfc-verify input
    rc = cli.verify_main([str(out / "gains.json"), "--preset", "paper-example-1", "--horizon", "0.2", "--paths", "8",
                          "--no-progress", "--no-compile"])
    assert rc == 3


@pytest.mark.slow  # 35 s; the choice itself: tests/test_tuning_select.py (fast)
def test_start_choice(tmp_path, capsys):
    # Default --start auto: the paper gains and their gentle variant (c_i = c_min + 0.1) are checked
    # on the check batch and the tuner starts from the better; the choice is recorded.
    out = tmp_path / "auto"
    # one check batch of 200 paths (batches of --verify-batch): one simulate call per candidate population
    cli.tune_main([*TINY, "--iterations", "0", "--check-paths", "200", "--verify-batch", "200", "--horizon", "1.5",
                   "--out", str(out)])
    data = json.loads((out / "gains.json").read_text())
    start = data["start"]
    assert set(start["candidates"]) == {"paper", "gentle"}
    assert start["chosen"] == "gentle"  # the paper gains violate on 7 of the 200 paths within 1.5 s
    assert start["gains"]["c"] == pytest.approx([1.6] * 3)
    assert start["candidates"]["paper"]["violations"] > 0 == start["candidates"]["gentle"]["violations"]
    assert "better of paper / gentle" in capsys.readouterr().err
    out2 = tmp_path / "gentle"
    cli.tune_main([*TINY, "--iterations", "0", "--start", "gentle", "--c-min", "1.7", "--out", str(out2)])
    data = json.loads((out2 / "gains.json").read_text())
    assert data["start"]["chosen"] is None and data["start"]["gains"]["c"] == pytest.approx([1.8] * 3)
    assert data["start"]["gains"]["zeta"] == 20.0  # only c moves


def test_tune_writes_the_figures_by_default(tmp_path, capsys):
    # Without --no-plots a run ends with trajectories.png (the table's designs on the recorded
    # held-out paths) and history.png, and says so; --no-plots leaves both out.
    pytest.importorskip("matplotlib")
    out = tmp_path / "run"
    args = [a for a in TINY if a != "--no-plots"]
    cli.tune_main([*args, "--iterations", "1", "--out", str(out)])
    assert (out / "trajectories.png").stat().st_size > 10_000 and (out / "history.png").stat().st_size > 5_000
    assert f"wrote {out / 'trajectories.png'}, {out / 'history.png'}" in capsys.readouterr().out


@pytest.mark.slow
def test_tune_exit_0_when_verified(tmp_path, safe_gains, capsys):
    out = tmp_path / "run"
    rc = cli.tune_main([*TINY, "--out", str(out), "--start", str(safe_gains), "--tune", "c", "--level", "0.5"])
    assert rc == 0
    data = json.loads((out / "gains.json").read_text())
    assert data["verified"] is True and data["verification"]["violations"] == 0
    assert "VERIFIED" in capsys.readouterr().out


@pytest.fixture
def no_simulation(monkeypatch):
    """Bad input must be answered before any simulation starts."""
    import cfc_torch

    def simulate(*args, **kwargs):
        raise AssertionError("a simulation started before the bad input was answered")

    monkeypatch.setattr(cfc_torch, "simulate", simulate)


_BAD_TUNE_FLAGS = [
    (["--iterations", "-1"], "--iterations -1"),
    (["--tune", "c,kappa"], "--tune c,kappa: .*unknown gain"),
    (["--config", "no/such/file.toml"], "cannot read"),
    (["--horizon", "0.15", "--dt", "0.1"], "whole number of steps"),
    (["--level", "2"], "--level 2.0: .*level"),
    *[([flag, value], f"{flag} {value}") for flag in ("--horizon", "--dt") for value in ("0", "-1", "nan", "inf")],
    *[([flag, value], f"{flag} {value}") for flag in ("--lr", "--adam-eps", "--tune-horizon", "--grad-clip", "--fd-step",
                                                      "--level", "--confidence") for value in ("0.0", "-1.0", "nan")],
    *[([flag, "-1"], f"{flag} -1") for flag in ("--paths", "--check-paths", "--check-every", "--verify-paths",
                                                 "--verify-batch", "--verify-batches-per-call", "--grad-checkpoint",
                                                 "--patience", "--random-search", "--threads")],
    (["--threads", "0"], "--threads 0: give an integer >= 1"),
    (["--check-tail-level", "nan"], "--check-tail-level nan"),
    (["--c-min", "nan"], "--c-min nan"),
    (["--seed", "-1"], "--seed: seed = -1"),
    (["--seed", str(2**40)], f"--seed: seed = {2**40}; give an int in"),
    (["--zeroth-order", "kappa"], "--zeroth-order kappa: .*unknown gain"),
    (["--box", "kappa=0.1,4"], "--box kappa=0.1,4: unknown gain 'kappa'"),
    (["--box", "kb=0.1"], "--box kb=0.1: give NAME=LO,HI with 0 < LO < HI"),
    (["--box", "kb=4,0.1"], "--box kb=4,0.1: give NAME=LO,HI"),
    (["--horizon", "30", "--tune-horizon", "10", "--dt", "0.003"], "minibatch horizon 10 s .* not a whole number"),
    *[(["--tune", "c,kb", "--kb-edge", value], f"--kb-edge {value}: kb_edge = .*; give the fraction .* in \\(0, 1\\]")
      for value in ("0", "2", "-1", "nan")],
]


@pytest.mark.parametrize("extra,message", _BAD_TUNE_FLAGS, ids=lambda v: " ".join(v) if isinstance(v, list) else "")
def test_tune_bad_input_exits_2(tmp_path, capsys, no_simulation, extra, message):
    import re

    rc = cli.tune_main([*TINY, "--out", str(tmp_path / "run"), *extra])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("error: ") and re.search(message, err), err
    assert not (tmp_path / "run").exists(), "bad input must be refused before the output folder is made"


def _gains_json(**override):
    g = {"c": [2.0] * 3, "a": [2.0] * 3, "gamma": [1.0] * 3, "sigma": [0.1] * 3, "zeta": 20.0}
    g.update(override)
    return json.dumps(g)


@pytest.mark.parametrize("content,message", [
    (_gains_json(c=[2.0, 2.0]), "has 2 channels, but the scenario has n = 3"),
    (_gains_json(c=[[2.0] * 3, [2.1] * 3]), "holds 2 candidates"),
    (_gains_json(a=-1.0), "Gains.a = .*entries <= 0"),
    (_gains_json(sigma="0.1"), "gains sigma = '0.1'; give a number"),
    (_gains_json(zeta=None), "gains zeta = None"),
    (_gains_json(c=[2.0, [2.0], 2.0]), "not numeric"),
    ('{"c": [2, 2, 2], "a": 2, "gamma": 1, "sigma": 0.1, "zeta": NaN}', "non-finite"),
    ("[1, 2, 3]", "must be an object"),
    (b"\xff\xfe{", "not a text file in UTF-8"),
    (None, "cannot read the gains file \\(Is a directory\\)"),
])
def test_bad_gains_files_exit_2(tmp_path, capsys, no_simulation, content, message):
    import re

    path = tmp_path / "g.json"
    if content is None:
        path.mkdir()
    elif isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    for main, args in ((cli.tune_main, [*TINY, "--start", str(path), "--out", str(tmp_path / "run")]),
                       (cli.verify_main, [str(path), "--preset", "paper-example-1", "--no-progress"])):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {path}") and re.search(message, err), err


def test_bad_output_paths_exit_2(tmp_path, capsys, no_simulation, safe_gains):
    existing = tmp_path / "a-file"
    existing.write_text("not a folder")
    cases = [
        (cli.tune_main, [*TINY, "--out", str(existing)], "--out .*a-file: an existing file, not a folder"),
        (cli.tune_main, [*TINY, "--out", str(existing / "sub")], "a-file is a file, so no folder can be made"),
        (cli.verify_main, [str(safe_gains), "--preset", "paper-example-1", "--json", str(tmp_path)],
         "--json .*: an existing folder; give a file name"),
        (cli.verify_main, [str(safe_gains), "--preset", "paper-example-1", "--json", str(existing / "v.json")],
         "a-file is a file"),
    ]
    if Path("/proc/self").is_dir():  # a folder no one can create files in, even root
        cases.append((cli.tune_main, [*TINY, "--out", "/proc/cfc-run"], "--out /proc/cfc-run: cannot write in /proc"))
    import re

    for main, args, message in cases:
        assert main(args) == 2
        err = capsys.readouterr().err
        assert re.search(message, err), err
    assert existing.read_text() == "not a folder"


def test_an_unreadable_checkpoint_exits_2(tmp_path, capsys, no_simulation):
    out = tmp_path / "run"
    out.mkdir()
    (out / "checkpoint.pt").write_bytes(b"\x00" * 10)
    for mode in (["--resume"], ["--resume", "auto"]):
        assert cli.tune_main([*TINY, "--out", str(out), *mode]) == 2
        assert "checkpoint.pt is not a readable checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize("extra,message", [
    (["--paths", "0"], "--paths 0"),
    (["--batch", "-1"], "--batch -1"),
    (["--level", "nan"], "--level nan"),
    (["--confidence", "1"], "--confidence 1.0"),
    (["--seed", "-3"], "--seed: seed = -3"),
    (["--threads", "0"], "--threads 0"),
    (["--horizon", "nan"], "--horizon nan"),
    (["--batches-per-call", "0"], "--batches-per-call 0: VerificationSettings.batches_per_call = 0; give an int >= 1"),
])
def test_verify_bad_flags_exit_2(tmp_path, capsys, no_simulation, safe_gains, extra, message):
    assert cli.verify_main([str(safe_gains), "--preset", "paper-example-1", "--no-progress", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err, err


def test_malformed_tuning_seeds_in_a_gains_file_exit_2(tmp_path, capsys, no_simulation, safe_gains):
    bad = tmp_path / "bad-seeds.json"
    bad.write_text(json.dumps({"gains": json.loads(safe_gains.read_text()), "seeds": {"tune": "0..100"}}))
    assert cli.verify_main([str(bad), "--preset", "paper-example-1", "--no-progress"]) == 2
    assert "seeds.tune = '0..100'; expected [lo, hi]" in capsys.readouterr().err


def test_tune_refuses_the_printed_example_2(tmp_path, capsys):
    rc = cli.tune_main(["--preset", "paper-example-2", "--out", str(tmp_path / "run"), "--iterations", "1"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "infeasible" in err and "kc_3" in err and "--allow-infeasible" in err


def test_argparse_errors_exit_2(tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli.tune_main(["--preset", "paper-example-7", "--out", str(tmp_path)])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        cli.tune_main(["--preset", "paper-example-1"])  # --out is required
    assert exc.value.code == 2


def test_out_folder_rules(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.tune_main([*TINY, "--out", str(out), "--resume"]) == 2
    assert "does not exist; run without --resume (or with --resume auto)" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_ctrl_c_saves_and_resume_gives_the_same_result(tmp_path, monkeypatch, capsys):
    ref = tmp_path / "ref"
    args = [*TINY, "--iterations", "3"]
    assert cli.tune_main([*args, "--out", str(ref)]) == 3
    expected = json.loads((ref / "gains.json").read_text())

    real_update = cli.Progress.update

    def interrupt(self, done, info=""):
        if self.label == "tune" and done == 2:
            raise KeyboardInterrupt
        real_update(self, done, info)

    out = tmp_path / "run"
    monkeypatch.setattr(cli.Progress, "update", interrupt)
    args_on = [a for a in args if a != "--no-progress"]  # the bar must exist to be interrupted
    assert cli.tune_main([*args_on, "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert "checkpoint saved" in err and "--resume" in err
    assert (out / "checkpoint.pt").is_file() and not (out / "gains.json").exists()
    assert cli.tune_main([*args_on, "--out", str(out)]) == 2  # not without --resume
    monkeypatch.setattr(cli.Progress, "update", real_update)
    assert cli.tune_main([*args, "--out", str(out), "--resume"]) == 3
    got = json.loads((out / "gains.json").read_text())
    assert got["gains"] == expected["gains"]
    assert _strip(got["history"]) == _strip(expected["history"])
    assert got["verification"]["violations"] == expected["verification"]["violations"]
    # resuming a finished run reprints it
    assert cli.tune_main([*args, "--out", str(out), "--resume"]) == 3
    # a different job cannot resume this folder
    assert cli.tune_main([*args, "--paths", "5", "--out", str(out), "--resume"]) == 2


def test_verify_happy_and_bad(tmp_path, safe_gains, capsys):
    rc = cli.verify_main([str(safe_gains), "--preset", "paper-example-1", "--horizon", "0.2", "--paths", "10",
                          "--level", "0.5", "--compare-paper", "--json", str(tmp_path / "v.json"), "--no-progress",
                          "--no-compile"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "VERIFIED" in printed and "paper" in printed
    rep = json.loads((tmp_path / "v.json").read_text())["reports"]["gains"]
    assert rep["violations"] == 0 and rep["verified"] and rep["role"] == "verify"
    assert cli.verify_main([str(PAPER), "--preset", "paper-example-1", "--horizon", "0.2", "--paths", "10",
                            "--no-progress", "--no-compile"]) == 3
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert cli.verify_main([str(bad), "--preset", "paper-example-1", "--no-progress"]) == 2
    assert "does not parse" in capsys.readouterr().err
    assert cli.verify_main([str(tmp_path / "none.json"), "--preset", "paper-example-1"]) == 2
    assert cli.verify_main([str(safe_gains), "--no-progress"]) == 2  # no scenario
    assert "no scenario" in capsys.readouterr().err
    clash = tmp_path / "clash.json"
    clash.write_text(json.dumps({"gains": json.loads(safe_gains.read_text()), "seeds": {"tune": [500_000, 500_010]}}))
    assert cli.verify_main([str(clash), "--preset", "paper-example-1", "--horizon", "0.2", "--paths", "4"]) == 2
    assert "used for tuning" in capsys.readouterr().err
    assert cli.verify_main([str(safe_gains), "--preset", "paper-example-2", "--paths", "4"]) == 2
    assert "infeasible" in capsys.readouterr().err


@pytest.mark.slow
def test_ctrl_c_while_the_tuner_sets_up_is_a_clean_interrupt(tmp_path, monkeypatch, capsys):
    # The window between the start-choice checkpoint and the tuner's own handler (a real
    # SIGINT once landed in torch's import inside the optimiser's construction).
    from tuning import optimise

    real = optimise._make_optimizer

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    out = tmp_path / "run"
    monkeypatch.setattr(optimise, "_make_optimizer", interrupted)
    assert cli.tune_main([*TINY, "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert "interrupted after iteration 0" in err and "--resume" in err
    monkeypatch.setattr(optimise, "_make_optimizer", real)
    assert cli.tune_main([*TINY, "--out", str(out), "--resume"]) in (0, 3)
    assert (out / "gains.json").is_file()


def test_ctrl_c_outside_the_tuner_handlers_is_reported_not_raised(tmp_path, monkeypatch, capsys):
    def run_job(*args, **kwargs):
        raise KeyboardInterrupt  # e.g. before the tuner's own handlers are in place

    monkeypatch.setattr(tune_cli, "run_job", run_job)
    out = tmp_path / "run"
    assert cli.tune_main([*TINY, "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert "interrupted; nothing saved yet" in err and "--resume" not in err.split("continue with:")[1]
    out.mkdir()
    (out / "checkpoint.pt").write_bytes(b"")
    assert cli.tune_main([*TINY, "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert f"checkpoint at {out / 'checkpoint.pt'}" in err and err.rstrip().endswith("--resume")


_CAUGHT_IN_EXEC = """
import sys
from tuning import cli
from tuning.cli import tune as tune_cli
from tuning.optimise import TuningInterrupted

def run_job(*args, **kwargs):  # a Ctrl-C landing in an exec of a string, caught as the tuner does
    try:
        exec("raise KeyboardInterrupt")
    except KeyboardInterrupt:
        raise TuningInterrupted(0, "ckpt.pt") from None

tune_cli.run_job = run_job
sys.exit(cli.tune_main(sys.argv[1:]))
"""


def test_interrupt_caught_inside_exec_still_exits_130(tmp_path):
    """`python -m` of the CLI exits 130 after an interrupt even if it landed inside an exec.

    CPython sets its unhandled-KeyboardInterrupt flag when a KeyboardInterrupt leaves an exec of a
    string, caught or not, and a `-m` run then dies of SIGINT (returncode -2); `tuning.cli.exits.interrupted`
    clears it.
    """
    (tmp_path / "ctrl_c_in_exec.py").write_text(_CAUGHT_IN_EXEC)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(Path(__file__).parents[1])]))
    res = subprocess.run([sys.executable, "-m", "ctrl_c_in_exec", *TINY, "--out", str(tmp_path / "run")], env=env,
                         capture_output=True, text=True, check=False, timeout=300)
    assert res.returncode == 130, res.stderr
    assert "interrupted after iteration 0; checkpoint saved to ckpt.pt" in res.stderr


@pytest.mark.slow
def test_real_sigint_and_resume(tmp_path):
    """A real Ctrl-C (SIGINT) to the console script, then --resume, equals an uninterrupted run."""
    # Eight iterations and the signal 0.2 s after the first checkpoint: the run cannot finish
    # first (with four iterations and 1 s it often had, and the test then checked no interrupt).
    args = [sys.executable, "-m", "tuning.cli", *TINY, "--iterations", "8", "--no-progress"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    ref = subprocess.run([*args, "--out", str(tmp_path / "ref")], env=env, capture_output=True, text=True, check=False)
    assert ref.returncode == 3, ref.stderr
    out = tmp_path / "run"
    proc = subprocess.Popen([*args, "--out", str(out)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 300
    while not (out / "checkpoint.pt").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "checkpoint saved to" in err
    res = subprocess.run([*args, "--out", str(out), "--resume"], env=env, capture_output=True, text=True, check=False)
    assert res.returncode == 3, res.stderr
    a = json.loads((tmp_path / "ref" / "gains.json").read_text())
    b = json.loads((out / "gains.json").read_text())
    assert a["gains"] == b["gains"] and _strip(a["history"]) == _strip(b["history"])


@pytest.mark.slow
def test_the_default_compiled_path_reports_its_engine(tmp_path, safe_gains, capsys):
    """cfc-verify compiles by default; its JSON says the compiled engine ran, or why it fell back."""
    out = tmp_path / "v.json"
    rc = cli.verify_main([str(safe_gains), "--preset", "paper-example-1", "--horizon", "0.05", "--paths", "6",
                          "--batch", "6", "--level", "0.5", "--json", str(out), "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    rep = json.loads(out.read_text())["reports"]["gains"]
    engine = rep["engine"]
    assert engine == "compiled" or (engine.startswith("eager (compile failed: ") and len(engine) > 30), engine
    assert rep["paths"] == 6 and rep["violations"] == 0


def test_ctrl_c_while_the_input_is_read_exits_130(tmp_path, monkeypatch, capsys, safe_gains):
    def load_config(path):  # e.g. a Ctrl-C while a plant module imports
        raise KeyboardInterrupt

    monkeypatch.setattr(tuning_job, "load_config", load_config)
    cfg = tmp_path / "c.toml"
    cfg.write_text("")
    assert cli.tune_main([*TINY, "--config", str(cfg), "--out", str(tmp_path / "run")]) == 130
    assert "interrupted before the run started" in capsys.readouterr().err
    assert cli.verify_main([str(safe_gains), "--preset", "paper-example-1", "--config", str(cfg)]) == 130
    assert "interrupted before verification started" in capsys.readouterr().err


def test_box_flag_sets_the_search_box_over_the_config(tmp_path):
    cfg = tmp_path / "box.toml"
    cfg.write_text('[scenario]\npreset = "paper-example-1"\n[box]\nkb = [0.2, 3.0]\nzeta = [2.0, 500.0]\n')
    argv = ["--config", str(cfg), "--tune", "c,zeta,kb", "--box", "kb=0.1,4", "--out", str(tmp_path / "run")]
    job = tuning_job.tune_job(as_request(tuning_job.TuneRequest, tune_parser().parse_args(argv)), argv)
    assert job.space.box["kb"] == (0.1, 4.0) and job.space.box["zeta"] == (2.0, 500.0)


# ---------------------------------------------------------------------------- inputs refused up front
ROOT_EXAMPLES = ROOT / "examples"


def _negative_kb_config(tmp_path: Path) -> Path:
    """examples/custom_plant.toml with kb_1's offset -1: the scenario's barrier is undefined from t = 0."""
    text = (ROOT_EXAMPLES / "custom_plant.toml").read_text()
    assert "offset = [1.0, 2.0]" in text
    text = text.replace("offset = [1.0, 2.0]", "offset = [-1.0, 2.0]").replace(
        '"custom_plant.py:', f'"{ROOT_EXAMPLES / "custom_plant.py"}:')
    cfg = tmp_path / "negative_kb.toml"
    cfg.write_text(text)
    return cfg


SMALL = ["--iterations", "1", "--paths", "4", "--horizon", "0.05", "--check-paths", "4", "--verify-paths", "4",
         "--verify-batch", "4", "--no-progress", "--no-compile"]


def test_allow_infeasible_runs_a_configs_negative_barrier_offset_unverified(tmp_path, capsys):
    cfg = _negative_kb_config(tmp_path)
    out = tmp_path / "run"
    assert cli.tune_main(["--config", str(cfg), "--out", str(out), *SMALL]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: scenario 'custom-pendulum' is infeasible") and "--allow-infeasible" in err
    assert not out.exists()
    assert cli.tune_main(["--config", str(cfg), "--out", str(out), *SMALL, "--allow-infeasible"]) == 3
    data = json.loads((out / "gains.json").read_text())
    assert data["verified"] is False and "infeasible" in data["verification"]["reason"]
    assert "kb_1(t) reaches -1 <= 0" in data["verification"]["reason"]
    gains = tmp_path / "g.json"
    gains.write_text(json.dumps({"c": [3.0, 3.0], "a": 2.0, "gamma": 1.0, "sigma": 0.1, "zeta": 20.0}))
    verify = [str(gains), "--config", str(cfg), "--horizon", "0.05", "--paths", "4", "--batch", "4", "--no-progress",
              "--no-compile"]
    capsys.readouterr()
    assert cli.verify_main(verify) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: scenario 'custom-pendulum' is infeasible") and "cfc-verify:" not in err
    assert "--allow-infeasible" in err and "dataclasses.replace" not in err
    assert cli.verify_main([*verify, "--allow-infeasible", "--json", str(tmp_path / "v.json")]) == 3
    rep = json.loads((tmp_path / "v.json").read_text())["reports"]["gains"]
    assert rep["verified"] is False and rep["paths"] == 4 and "infeasible" in rep["reason"]


def test_a_gains_file_with_a_negative_kb_offset_is_refused_naming_the_file(tmp_path, capsys, no_simulation):
    design = json.loads(_gains_json())
    design["kb"] = {"offset": [-1.0, 5.0, 6.0], "amplitude": [0.0, 0.0, 0.0], "omega": [1.0, 1.0, 1.0]}
    path = tmp_path / "negative_kb.json"
    path.write_text(json.dumps(design))
    out = tmp_path / "run"
    cases = [(cli.verify_main, [str(path), "--preset", "paper-example-1", "--no-progress"]),
             (cli.verify_main, [str(path), "--preset", "paper-example-1", "--no-progress", "--allow-infeasible"]),
             (cli.tune_main, [*TINY, "--start", str(path), "--out", str(out)]),
             (cli.tune_main, [*TINY, "--reference", f"mine={path}", "--out", str(out)])]
    for main, args in cases:
        assert main(args) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {path}: the gains' kb_1(t) reaches -1 <= 0"), err
        assert "offset above the sum of its |amplitude|" in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("env", [{"WORLD_SIZE": "2"}, {"WORLD_SIZE": "2", "RANK": "0"}])
def test_world_size_without_a_launcher_exits_2(tmp_path, capsys, monkeypatch, no_simulation, safe_gains, env):
    for name in ("WORLD_SIZE", "RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    missing = [n for n in ("RANK", "MASTER_ADDR", "MASTER_PORT") if n not in env]
    for main, args in ((cli.tune_main, [*TINY, "--out", str(tmp_path / "run")]),
                       (cli.verify_main, [str(safe_gains), "--preset", "paper-example-1", "--no-progress"])):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: WORLD_SIZE = '2', but {', '.join(missing)} ") and "torchrun" in err, err
        assert "unset WORLD_SIZE" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_a_half_written_checkpoint_exits_2_naming_the_file_and_the_fix(tmp_path, capsys, no_simulation):
    # A checkpoint of this size cut in half makes torch's reader fail with an OSError (EINVAL).
    import torch

    from tuning.io import save_checkpoint

    out = tmp_path / "run"
    ckpt = out / "checkpoint.pt"
    save_checkpoint(ckpt, {"theta": torch.arange(3000.0), "history": [{"cost": 1.0}] * 20, "phase": "tuning"})
    data = ckpt.read_bytes()
    ckpt.write_bytes(data[: len(data) // 2])
    for mode in (["--resume"], ["--resume", "auto"]):
        assert cli.tune_main([*TINY, "--out", str(out), *mode]) == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.startswith(f"error: {ckpt} is not a readable checkpoint (cut short or damaged"), err
        assert err.endswith("delete it to start afresh, or pick a new --out"), err


@pytest.mark.parametrize("which", ["tune", "verify"])
def test_help_stands_alone(which):
    # --help names no file a user does not have (SPEC, NUMERICS, a source file), every flag has
    # help text, and the exit codes are listed.
    import re

    from tuning.cli import parsers

    parser = parsers.tune_parser() if which == "tune" else parsers.verify_parser()
    text = parser.format_help()
    assert not re.findall(r"SPEC|NUMERICS|\w+\.py\b", text)
    assert all(a.help for a in parser._actions), [a.option_strings for a in parser._actions if not a.help]
    assert "exit codes:" in text and "2 bad input" in text and "130 interrupted" in text


def test_the_heartbeat_says_compiling_only_until_the_first_step():
    # "... verification: ... (compiling first): 30 s so far" while the first batch compiles; once a
    # step has run the line drops "(compiling first)" and keeps the phase's clock.
    import io
    import time

    from tuning.cli.progress import COMPILING_FIRST, Console, Heartbeat

    out = io.StringIO()
    beat = Heartbeat(Console(out), interval=0.05)
    try:
        beat.doing("verification: 4 designs on 12000 paths" + COMPILING_FIRST)
        time.sleep(1.3)
        before = out.getvalue().splitlines()
        beat.compiled()
        time.sleep(1.3)
        after = out.getvalue().splitlines()[len(before):]
    finally:
        beat.stop()
    assert before and all(COMPILING_FIRST.strip() in ln for ln in before)
    assert after and all("compiling" not in ln and "verification: 4 designs" in ln for ln in after)
    assert int(after[-1].rsplit(": ", 1)[1].split()[0]) >= 2  # the clock was not reset at compiled()
