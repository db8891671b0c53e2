"""tuning.distributed and verification over torch.distributed ranks (gloo on loopback, 2 processes).

The ranks are subprocesses with torchrun's environment (WORLD_SIZE, RANK, MASTER_ADDR, a free
MASTER_PORT); the command-line test runs torchrun itself. Every comparison with one process
is exact (the reports' dicts, wall times aside), except the gradient mean, which is equal to
float rounding by construction.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

import cfc_torch
from tuning import distributed
from tuning.cost import CostWeights, cost
from tuning.ledger import Ledger, LedgerError, ledgers_in, path_in, verification_key
from tuning.verify import VerificationSettings, verify_population

ROOT = Path(__file__).resolve().parents[1]
SAFE = cfc_torch.Gains.uniform(3, c=2.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)
LAUNCH_TIMEOUT = 240  # seconds for one 2-rank launch; a hang fails the test instead of blocking the suite

# Settings shared by the worker scripts and the single-process references (built the same way on both).
COMMON = textwrap.dedent("""
    import json, os, sys
    import torch
    torch.set_num_threads(1)
    import cfc_torch
    from tuning.verify import VerificationSettings, verify_population
    EX1 = cfc_torch.presets.paper_example_1()
    SAFE = cfc_torch.Gains.uniform(3, c=2.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)
    HOT = cfc_torch.Gains.uniform(3, c=20.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)  # violates within 0.1 s
    CASES = {
        # 5 batches (the last of 10 paths) over 2 ranks: the last round leaves rank 1 without a batch.
        "population": ([EX1.paper_gains, HOT], VerificationSettings(paths=110, batch=25, t_final=0.3, seed=3)),
        # HOT stops early after batch 0; rank 1's batch 1 ran with it and runs again without it.
        "early_stop": ([SAFE, HOT, EX1.paper_gains], VerificationSettings(paths=80, batch=20, t_final=0.3, seed=1,
                                                                        early_stop=True, level=0.05,
                                                                        brownian_bridge=True)),
        "one": ([HOT], VerificationSettings(paths=50, batch=20, t_final=0.2, seed=7, role="check")),
    }
    def strip(rep):
        d = rep.to_dict()
        d.pop("wall_s")
        return d
    def tiny_tune():
        # 3 Adam steps on a 7-path float64 minibatch (split 4 + 3 over 2 ranks), zeta by central
        # differences; the iterates after each step and the minibatch losses.
        from tuning.optimise import tune
        from tuning.params import GainSpace, gentle_start
        from tuning.settings import TunerSettings
        ts = TunerSettings(iterations=3, paths=7, horizon=0.05, dtype="float64", check_every=0, check_paths=6,
                           seed=2, compile=False, patience=None)
        vs = VerificationSettings(t_final=0.05, batch=6, compile=False)
        steps = []
        space = GainSpace(start=gentle_start(EX1.paper_gains, 3), n=3, tune="c,a,zeta")
        tune(EX1, space, settings=ts, verification=vs,
             callback=lambda record, state: steps.append([[record[k] for k in space.labels()], record["cost"],
                                                         record["paths_simulated"]]))
        return steps
    def tiny_random_search():
        # 7 candidates in groups of 2 (4 groups: 2 per rank), screened and their short list checked.
        from tuning.params import GainSpace, gentle_start
        from tuning.random_search import random_search
        from tuning.settings import TunerSettings
        ts = TunerSettings(iterations=4, paths=5, horizon=0.05, check_every=2, check_paths=6, seed=3,
                           compile=False)
        space = GainSpace(start=gentle_start(EX1.paper_gains, 3), n=3, tune="c,zeta")
        rs = random_search(EX1, space, candidates=7, settings=ts, group=2,
                           verification=VerificationSettings(t_final=0.05, batch=6, compile=False))
        return {"candidates": [c.to_dict() for c in rs.candidates], "checks": [c.to_dict() for c in rs.checks],
                "source": rs.source}
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1")
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT", "TORCHELASTIC_RESTART_COUNT"):
        env.pop(name, None)
    env.update(extra)
    return env


def _launch(tmp_path: Path, code: str, *, world: int = 2, only_rank0: bool = False,
            **extra: str) -> list[subprocess.CompletedProcess]:
    """Run `code` as `world` ranks of one gloo job; their (returncode, stdout, stderr) in rank order.

    only_rank0: wait for rank 0 alone, then kill the others (a rank that hangs on purpose).
    """
    script = tmp_path / f"worker_{time.monotonic_ns()}.py"
    script.write_text(COMMON + textwrap.dedent(code))
    port = str(_free_port())
    procs = [subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=_env(WORLD_SIZE=str(world), RANK=str(r), LOCAL_RANK=str(r), MASTER_ADDR="127.0.0.1",
                                       MASTER_PORT=port, **extra))
             for r in range(world)]
    deadline = time.monotonic() + LAUNCH_TIMEOUT
    out = []
    try:
        for p in procs[:1] if only_rank0 else procs:
            so, se = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            out.append(subprocess.CompletedProcess(p.args, p.returncode, so, se))
    except subprocess.TimeoutExpired:
        pytest.fail(f"the {world}-rank job did not finish within {LAUNCH_TIMEOUT} s (a hang)")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.communicate()
    return out


def _reference(case: str) -> list[dict]:
    ns: dict = {}
    exec(COMMON, ns)  # noqa: S102 - the same case definitions as the workers
    cands, settings = ns["CASES"][case]
    return [ns["strip"](r) for r in verify_population(ns["EX1"], cands, settings)]


# ---------------------------------------------------------------------------- helpers without processes
@pytest.mark.parametrize("world", [1, 2, 3, 4, 5])
def test_batches_of_is_disjoint_and_complete(world):
    for n in range(23):
        for start in (0, 1, 4):
            sets = [set(distributed.batches_of(n, r, world, start)) for r in range(world)]
            assert sum(len(x) for x in sets) == len(set().union(*sets))  # disjoint
            assert set().union(*sets) == set(range(start, n))  # every batch
            assert max(map(len, sets)) - min(map(len, sets)) <= 1  # balanced
    with pytest.raises(ValueError, match="rank = 2"):
        distributed.batches_of(4, 2, 2)


def test_single_process_answers_rank_0_of_1(monkeypatch):
    for name in ("WORLD_SIZE", "RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(name, raising=False)
    assert not distributed.launched() and not distributed.setup()
    assert (distributed.rank(), distributed.world_size(), distributed.is_main()) == (0, 1, True)
    assert distributed.gather({"a": 1}) == [{"a": 1}] and distributed.broadcast(5) == 5
    g = torch.tensor([1.0, -2.0])
    assert torch.equal(distributed.weighted_mean_grad(g, 3), g)
    assert distributed.path_slice(7) == slice(0, 7)


@pytest.mark.parametrize("present", [(), ("RANK",), ("RANK", "MASTER_ADDR")])
def test_world_size_without_the_rest_of_a_launch_is_refused(monkeypatch, present):
    for name in ("WORLD_SIZE", "RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("WORLD_SIZE", "4")
    for name in present:
        monkeypatch.setenv(name, "0" if name == "RANK" else "127.0.0.1")
    missing = [n for n in ("RANK", "MASTER_ADDR", "MASTER_PORT") if n not in present]
    with pytest.raises(distributed.LaunchError, match=f"WORLD_SIZE = '4', but {', '.join(missing)} (is|are) not set"
                       ".*torchrun --standalone --nproc_per_node=4 .*or unset WORLD_SIZE"):
        distributed.setup()
    monkeypatch.setenv("WORLD_SIZE", "1")  # one process, as asked: nothing to refuse
    assert not distributed.setup() and distributed.world_size() == 1


def test_timeout_env_is_checked(monkeypatch):
    monkeypatch.setenv(distributed.ENV_TIMEOUT, "soon")
    with pytest.raises(distributed.LaunchError, match="CFC_DIST_TIMEOUT = 'soon'"):
        distributed.timeout_s()
    monkeypatch.setenv(distributed.ENV_TIMEOUT, "12.5")
    assert distributed.timeout_s() == 12.5


def test_importing_tuning_initialises_no_process_group():
    code = "import tuning, tuning.cli, cfc_torch, torch.distributed as d; print(d.is_initialized())"
    res = subprocess.run([sys.executable, "-c", code], env=_env(WORLD_SIZE="2", RANK="0", MASTER_ADDR="127.0.0.1",
                                                                 MASTER_PORT="1"),
                         capture_output=True, text=True, timeout=120, check=True)
    assert res.stdout.strip() == "False"


def test_the_kept_worst_ratios_give_the_tail_and_top_of_all_paths(ex1):
    """Batches keep only their largest ratios; the tail estimate and top 10 are those of every path."""
    hot = cfc_torch.Gains.uniform(3, c=20.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)  # most paths violate
    s = VerificationSettings(paths=120, batch=40, t_final=0.2, seed=2, precision="exact")  # float64 ratios
    reps = verify_population(ex1, [SAFE, hot], s)
    worst: list[list[float]] = [[], []]
    for seed in s.seeds():
        r = cfc_torch.simulate(ex1, cfc_torch.Gains.stack([SAFE, hot]), t_final=0.2, n_paths=40, seed=seed,
                               record_every=None)
        w = torch.maximum(r.peak_x.max(dim=-1).values, r.peak_xi.max(dim=-1).values).to(torch.float64)
        for i in range(2):
            worst[i] += w[i].tolist()
    assert sum(v >= 1 for v in worst[1]) > 11 > sum(v >= 1 for v in worst[0])  # both branches of the tail
    for rep, w in zip(reps, worst, strict=True):
        assert rep.worst_ratios == sorted(w, reverse=True)[:10]
        assert rep.tail_probability == cfc_torch.tail_exceedance(w, 120)


# ---------------------------------------------------------------------------- the ledger (one process)
@pytest.mark.slow
def test_ledger_resume_equals_an_uninterrupted_run(ex1, tmp_path):
    s = VerificationSettings(paths=120, batch=30, t_final=0.4, seed=4)
    whole = verify_population(ex1, [ex1.paper_gains, SAFE], s)
    path = tmp_path / "ledger.jsonl"

    class Stop(Exception):
        pass

    def stop_after_two(done, total):
        if done >= 60:
            raise Stop

    with pytest.raises(Stop):
        verify_population(ex1, [ex1.paper_gains, SAFE], s, ledger=path, progress=stop_after_two)
    assert len(path.read_text().splitlines()) == 1 + 2  # header and the two folded batches
    with path.open("a") as fh:
        fh.write('{"batch": 2, "seed": ')  # a line cut short by a crash: dropped on reopening
    simulated = []
    resumed = verify_population(ex1, [ex1.paper_gains, SAFE], s, ledger=path, progress=lambda d, t: simulated.append(d))
    assert simulated == [60, 90, 120]  # two batches from the ledger, two simulated
    for a, b in zip(whole, resumed, strict=True):
        assert {**a.to_dict(), "wall_s": 0} == {**b.to_dict(), "wall_s": 0}
    assert len(path.read_text().splitlines()) == 1 + 4


def test_ledger_of_another_verification_is_refused(ex1, tmp_path):
    s = VerificationSettings(paths=20, batch=10, t_final=0.2, seed=4)
    path = tmp_path / "ledger.jsonl"
    verify_population(ex1, [SAFE], s, ledger=path)
    with pytest.raises(LedgerError, match=r"differs in paths, seed\)"):
        verify_population(ex1, [SAFE], VerificationSettings(paths=30, batch=10, t_final=0.2, seed=5), ledger=path)
    with pytest.raises(LedgerError, match="differs in candidates"):
        verify_population(ex1, [ex1.paper_gains], s, ledger=path)
    other = tmp_path / "not_a_ledger.jsonl"
    other.write_text('{"x": 1}\n')
    key = verification_key(ex1, [SAFE], s, t_final=0.2, dt=1e-3)
    with pytest.raises(LedgerError, match="is not a verification ledger"):
        Ledger.open(other, key)
    with pytest.raises(LedgerError, match="cannot create it"):
        Ledger.open(other / "ledger.jsonl", key)  # under a file


def test_cfc_verify_refuses_another_verifications_ledger(tmp_path, capsys):
    from tuning.cli import verify_main

    gains = tmp_path / "gains.json"
    gains.write_text(SAFE.to_json())
    args = [str(gains), "--preset", "paper-example-1", "--horizon", "0.1", "--paths", "10", "--batch", "10",
            "--no-compile", "--no-progress", "--ledger", str(tmp_path / "ledger.jsonl")]
    assert verify_main(args) == 3
    capsys.readouterr()
    assert verify_main([*args, "--seed", "3"]) == 2
    err = capsys.readouterr().err
    assert "error: ledger" in err and "belongs to another verification (differs in seed)" in err


def test_ledgers_in_keeps_one_file_per_held_out_verification(ex1, tmp_path):
    s = VerificationSettings(paths=20, batch=10, t_final=0.2, seed=4)
    with ledgers_in(tmp_path / "ledger"):
        verify_population(ex1, [SAFE], s)
        verify_population(ex1, [SAFE], VerificationSettings(paths=20, batch=10, t_final=0.2, seed=4, role="check"))
    key = verification_key(ex1, [SAFE], s, t_final=0.2, dt=ex1.dt)
    assert [p.name for p in (tmp_path / "ledger").iterdir()] == [path_in(tmp_path / "ledger", key).name]
    verify_population(ex1, [SAFE], dataclasses.replace(s, seed=6))  # outside the block: no ledger
    assert len(list((tmp_path / "ledger").iterdir())) == 1


# ---------------------------------------------------------------------------- two ranks
TWO_RANK_WORKER = """
import tuning.verify
from tuning import distributed
from tuning.cost import CostWeights, cost
V = sys.modules["tuning.verify"]
real, calls = V._simulate_call, []
V._simulate_call = lambda *a, **k: calls.extend(k["batches"]) or real(*a, **k)
assert distributed.setup()
out = {"rank": distributed.rank(), "world": distributed.world_size(), "reports": {}, "batches": {}}
for name, (c, s) in CASES.items():
    calls.clear()
    out["reports"][name] = [strip(r) for r in verify_population(EX1, c, s)]
    out["batches"][name] = list(calls)
# The weighted gradient mean: 7 paths of one noise tensor split 4 + 3 over the ranks.
eps = cfc_torch.noise.make_noise(50, 7, 1, seed=11, dtype=torch.float64)
theta = torch.tensor([2.0, 0.1], dtype=torch.float64)
def grad_on(sl, th):
    th = th.clone().requires_grad_(True)
    g = cfc_torch.Gains.uniform(3, c=1.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)
    g = cfc_torch.Gains(c=th[0].expand(3), a=g.a, gamma=g.gamma, sigma=th[1].expand(3), zeta=g.zeta)
    res = cfc_torch.simulate(EX1, g, t_final=0.05, noise=eps[:, sl], record_every=None)
    cost(res, CostWeights()).total.backward()
    return th.grad
sl = distributed.path_slice(7)
out["slice"] = [sl.start, sl.stop]
out["grad"] = distributed.weighted_mean_grad(grad_on(sl, theta), sl.stop - sl.start).tolist()
# Three SGD steps on the split batch: every rank holds the same parameters after each.
th, steps = theta.clone(), []
for _ in range(3):
    th = th - 0.05 * distributed.weighted_mean_grad(grad_on(sl, th), sl.stop - sl.start)
    steps.append(th.tolist())
out["steps"] = steps
out["tune"] = tiny_tune()
out["random"] = tiny_random_search()
print("RESULT " + json.dumps(out))
"""


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    """One 2-rank launch that runs every case; each rank's parsed output."""
    runs = _launch(tmp_path_factory.mktemp("two_ranks"), TWO_RANK_WORKER)
    outs = []
    for r, res in enumerate(runs):
        assert res.returncode == 0, f"rank {r} failed:\n{res.stderr[-3000:]}"
        line = next(ln for ln in res.stdout.splitlines() if ln.startswith("RESULT "))
        outs.append(json.loads(line[len("RESULT "):]))
    return outs


@pytest.mark.parametrize("case", ["population", "early_stop", "one"])
@pytest.mark.slow
def test_two_ranks_give_the_single_process_reports(two_ranks, case):
    ref = _reference(case)
    assert [o["world"] for o in two_ranks] == [2, 2] and [o["rank"] for o in two_ranks] == [0, 1]
    for out in two_ranks:
        assert out["reports"][case] == ref  # counts, bound, first violation, metrics, tail, seeds: exact
    simulated = {"population": [[0, 2, 4], [1, 3]], "one": [[0, 2], [1]],
                 # round 1: batches 0, 1; HOT stops after 0, so batch 1 runs again in round 2 (with 2)
                 "early_stop": [[0, 1, 3], [1, 2]]}[case]
    assert [o["batches"][case] for o in two_ranks] == simulated
    if case == "population":
        assert 0 < ref[1]["violations"] < ref[1]["paths"] and ref[1]["metrics"]["first_violation_s"] is not None
        assert ref[0]["tail_probability"] is not None and len(ref[1]["worst_ratios"]) == 10
    if case == "early_stop":
        assert ref[1]["early_stopped"] and ref[1]["paths"] == 20 < ref[0]["paths"] == ref[2]["paths"] == 80
        assert ref[0]["bridge_expected_extra"] is not None


@pytest.mark.slow  # the two-rank launch behind `two_ranks`: about 30 s
def test_weighted_gradient_mean_equals_the_union_batch(two_ranks, ex1):
    assert [o["slice"] for o in two_ranks] == [[0, 4], [4, 7]]
    eps = cfc_torch.noise.make_noise(50, 7, 1, seed=11, dtype=torch.float64)

    def grad_on(th):
        th = th.clone().requires_grad_(True)
        g = cfc_torch.Gains.uniform(3, c=1.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)
        g = cfc_torch.Gains(c=th[0].expand(3), a=g.a, gamma=g.gamma, sigma=th[1].expand(3), zeta=g.zeta)
        cost(cfc_torch.simulate(ex1, g, t_final=0.05, noise=eps, record_every=None), CostWeights()).total.backward()
        return th.grad

    theta = torch.tensor([2.0, 0.1], dtype=torch.float64)
    union = grad_on(theta)
    assert float(union.abs().min()) > 0  # a gradient that could be wrong
    for out in two_ranks:
        assert out["grad"] == pytest.approx(union.tolist(), rel=1e-12, abs=0)
    # An unweighted mean of the two ranks' gradients (4 and 3 paths) would not match the union.
    assert two_ranks[0]["steps"] == two_ranks[1]["steps"]  # bit-identical parameters on both ranks
    th = theta.clone()
    for got in two_ranks[0]["steps"]:
        th = th - 0.05 * grad_on(th)
        assert got == pytest.approx(th.tolist(), rel=1e-12, abs=0)


@pytest.mark.slow  # the two-rank launch behind `two_ranks`
def test_tuner_steps_on_two_ranks_equal_one_process_with_the_union_batch(two_ranks):
    """tune under torchrun splits each minibatch (and ζ's probes) over the ranks: the iterates
    and losses equal one process's on the whole batch, to float64 rounding, bit-identical on the ranks."""
    ns: dict = {}
    exec(COMMON, ns)  # noqa: S102 - the same settings as the workers
    one = ns["tiny_tune"]()
    assert len(one) == 3 and one[0][0] != one[-1][0]  # three steps that moved
    assert [[p for *_, p in o["tune"]] for o in two_ranks] == [[4] * 3, [3] * 3] and [p for *_, p in one] == [7] * 3
    assert [s[:2] for s in two_ranks[0]["tune"]] == [s[:2] for s in two_ranks[1]["tune"]]
    for (theta, loss, _), (theta1, loss1, _) in zip(two_ranks[0]["tune"], one, strict=True):
        assert theta == pytest.approx(theta1, rel=1e-9, abs=1e-12) and loss == pytest.approx(loss1, rel=1e-9)


@pytest.mark.slow  # the two-rank launch behind `two_ranks`
def test_random_search_on_two_ranks_equals_one_process(two_ranks):
    """Each rank screens its own candidate groups; the gathered screening, checks and pick are one process's."""
    ns: dict = {}
    exec(COMMON, ns)  # noqa: S102 - the same settings as the workers
    one = json.loads(json.dumps(ns["tiny_random_search"]()))
    assert [r["index"] for r in one["candidates"]] == list(range(7))
    assert two_ranks[0]["random"] == one and two_ranks[1]["random"] == one


def test_unweighted_mean_would_differ(ex1):
    """The weighting matters: 4 + 3 paths, so the plain mean of two slice gradients is off."""
    eps = cfc_torch.noise.make_noise(50, 7, 1, seed=11, dtype=torch.float64)
    grads = []
    for sl in (slice(0, 4), slice(4, 7), slice(0, 7)):
        c = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
        g = cfc_torch.Gains.uniform(3, c=1.0, a=2.0, gamma=1.0, sigma=0.1, zeta=20.0)
        g = cfc_torch.Gains(c=c.expand(3), a=g.a, gamma=g.gamma, sigma=g.sigma, zeta=g.zeta)
        cost(cfc_torch.simulate(ex1, g, t_final=0.05, noise=eps[:, sl], record_every=None), CostWeights()).total.backward()
        grads.append(float(c.grad))
    assert (4 * grads[0] + 3 * grads[1]) / 7 == pytest.approx(grads[2], rel=1e-12)
    assert (grads[0] + grads[1]) / 2 != pytest.approx(grads[2], rel=1e-6)


# ---------------------------------------------------------------------------- faults
KILL_WORKER = """
import tuning.verify
from tuning import distributed
V = sys.modules["tuning.verify"]  # the module (the package's name `verify` is the function)
from tuning.cli import tune_main, verify_main
MODE = os.environ["FAULT_MODE"]
FIRST_TRY = os.environ.get("TORCHELASTIC_RESTART_COUNT", "0") == "0"
real, calls = V._simulate_call, []
def faulty(*a, **k):
    calls.append(1)
    if distributed.rank() == 1 and len(calls) == 2:
        if MODE == "kill" or (MODE == "kill-once" and FIRST_TRY):
            os._exit(7)  # dies mid-verification, after its first batch
        if MODE == "hang":
            import time
            time.sleep(3600)
    return real(*a, **k)
V._simulate_call = faulty
main = tune_main if os.environ.get("COMMAND") == "cfc-tune" else verify_main
code = main(os.environ["ARGS"].split())
sys.stdout = sys.__stdout__
print(f"SIMULATED {len(calls)}")
sys.exit(code)
"""


def _gains_file(tmp_path: Path) -> Path:
    path = tmp_path / "gains.json"
    path.write_text(SAFE.to_json())
    return path


FAULT_ARGS = "--preset paper-example-1 --horizon 0.2 --paths 80 --batch 20 --no-compile --no-progress"


@pytest.mark.slow
def test_a_hung_rank_gives_a_clear_error_within_the_timeout(tmp_path):
    args = f"{_gains_file(tmp_path)} {FAULT_ARGS}"
    t0 = time.monotonic()
    rank0 = _launch(tmp_path, KILL_WORKER, only_rank0=True, FAULT_MODE="hang", ARGS=args, CFC_DIST_TIMEOUT="8")[0]
    assert rank0.returncode == distributed.EXIT_RANK_FAILURE, rank0.stderr[-2000:]
    assert "error: rank 0 of the 2-rank job: the gather of per-batch results failed" in rank0.stderr
    assert "Timed out" in rank0.stderr and "8 s timeout" in rank0.stderr and "CFC_DIST_TIMEOUT" in rank0.stderr
    assert "Traceback" not in rank0.stderr
    assert time.monotonic() - t0 < LAUNCH_TIMEOUT  # rank 0 gave up after 8 s, not after the hung rank's hour


@pytest.mark.slow
def test_a_killed_rank_gives_a_clear_error_and_a_rerun_continues_from_the_ledger(tmp_path, ex1):
    """Rank 1 dies mid-job: rank 0 stops with one clear error; the same command again ends with
    the result of an uninterrupted run, simulating only the batches the ledger lacks."""
    ledger, out = tmp_path / "ledger.jsonl", tmp_path / "out.json"
    args = f"{_gains_file(tmp_path)} {FAULT_ARGS} --compare-paper --ledger {ledger} --json {out}"
    first = _launch(tmp_path, KILL_WORKER, FAULT_MODE="kill", ARGS=args, CFC_DIST_TIMEOUT="60")
    assert first[0].returncode == distributed.EXIT_RANK_FAILURE, first[0].stderr[-2000:]
    assert first[1].returncode == 7
    assert "error: rank 0 of the 2-rank job: the gather of per-batch results failed" in first[0].stderr
    assert "another rank died" in first[0].stderr and "Traceback" not in first[0].stderr
    assert len(ledger.read_text().splitlines()) == 1 + 2 and not out.exists()  # the first round's two batches
    second = _launch(tmp_path, KILL_WORKER, FAULT_MODE="count", ARGS=args)
    assert [r.returncode for r in second] == [3, 3], second[0].stderr[-2000:]  # 80 paths: not verified
    assert len(ledger.read_text().splitlines()) == 1 + 4
    got = json.loads(out.read_text())["reports"]
    s = VerificationSettings(paths=80, batch=20, t_final=0.2, dt=ex1.dt, seed=0, compile=False)
    ref = verify_population(ex1, [SAFE, ex1.paper_gains], s)
    for name, rep in zip(("gains", "paper"), ref, strict=True):
        assert {**got[name], "wall_s": 0} == {**json.loads(json.dumps(rep.to_dict())), "wall_s": 0}
    assert [int(r.stdout.split("SIMULATED ")[1]) for r in second] == [1, 1]  # batches 2 and 3 only


def _torchrun(tmp_path: Path, code: str, *, max_restarts: int = 0, **extra: str) -> subprocess.CompletedProcess:
    script = tmp_path / f"torchrun_worker_{time.monotonic_ns()}.py"
    script.write_text(COMMON + textwrap.dedent(code))
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           f"--max-restarts={max_restarts}", "--monitor-interval=0.5", str(script)],
                          env=_env(**extra), capture_output=True, text=True, timeout=LAUNCH_TIMEOUT, check=False)


@pytest.mark.slow
def test_torchrun_max_restarts_continues_cfc_verify_from_its_ledger(tmp_path, ex1):
    """Rank 1 dies on the first try; torchrun starts both ranks again, which continue from the ledger."""
    ledger, out = tmp_path / "ledger.jsonl", tmp_path / "out.json"
    args = f"{_gains_file(tmp_path)} {FAULT_ARGS} --ledger {ledger} --json {out}"
    res = _torchrun(tmp_path, KILL_WORKER, max_restarts=1, FAULT_MODE="kill-once", ARGS=args)
    assert res.returncode == 0, res.stderr[-3000:]  # finished (not verified: 80 paths) on the second try
    assert "SIMULATED 1" in res.stdout  # rank 0's second try: batch 2 only (0 and 1 from the ledger)
    got = json.loads(out.read_text())["reports"]["gains"]
    ref = verify_population(ex1, [SAFE], VerificationSettings(paths=80, batch=20, t_final=0.2, dt=ex1.dt, seed=0))
    assert {**got, "wall_s": 0} == {**json.loads(json.dumps(ref[0].to_dict())), "wall_s": 0}


@pytest.mark.slow
def test_torchrun_max_restarts_resumes_cfc_tune(tmp_path):
    """A restarted cfc-tune resumes from its checkpoint by itself and writes the uninterrupted run's gains."""
    args = ("--preset paper-example-1 --iterations 1 --paths 4 --horizon 0.1 --check-every 1 --check-paths 40 "
            "--verify-paths 60 --verify-batch 20 --no-progress --no-compile --out ")
    one = subprocess.run([sys.executable, "-c", TUNE_MAIN, *(args + str(tmp_path / "one")).split()], env=_env(),
                         capture_output=True, text=True, timeout=LAUNCH_TIMEOUT, check=False)
    res = _torchrun(tmp_path, KILL_WORKER, max_restarts=1, FAULT_MODE="kill-once", COMMAND="cfc-tune",
                    ARGS=args + str(tmp_path / "two"))
    assert one.returncode in (0, 3) and res.returncode == 0, res.stderr[-3000:]
    a, b = (json.loads((tmp_path / n / "gains.json").read_text()) for n in ("one", "two"))
    for d in (a, b):
        d.pop("command"), d.pop("argv")
    _assert_close(_no_wall(a), _no_wall(b))


# ---------------------------------------------------------------------------- the command line under torchrun
CLI_MAIN = "import sys; from tuning.cli import verify_main; sys.exit(verify_main())"


@pytest.mark.slow
def test_torchrun_cfc_verify_equals_one_process(tmp_path):
    gains = _gains_file(tmp_path)
    args = [str(gains), "--preset", "paper-example-1", "--horizon", "0.2", "--paths", "100", "--batch", "25",
            "--no-compile", "--compare-paper", "--seed", "2", "--no-progress"]
    one = subprocess.run([sys.executable, "-c", CLI_MAIN, *args, "--json", str(tmp_path / "one.json")], env=_env(),
                         capture_output=True, text=True, timeout=LAUNCH_TIMEOUT, check=False)
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                          "--no-python", sys.executable, "-c", CLI_MAIN, *args, "--json", str(tmp_path / "two.json")],
                         env=_env(), capture_output=True, text=True, timeout=LAUNCH_TIMEOUT, check=False)
    # 100 paths cannot verify at 1e-3: exit 3 alone, 0 under torchrun (which counts 3 as a failure).
    assert (one.returncode, two.returncode) == (3, 0), two.stderr[-3000:]
    assert two.stdout == one.stdout  # the table and the verdict, printed once (rank 0)
    assert two.stderr.count("cfc-verify: ") == 1
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("one", "two"))
    for rep in (*a["reports"].values(), *b["reports"].values()):
        rep.pop("wall_s")
    assert a["reports"] == b["reports"]


TUNE_MAIN = "import sys; from tuning.cli import tune_main; sys.exit(tune_main())"


def _no_wall(obj):
    """obj without wall times and per-rank path counts (rank 0's share of a split minibatch)."""
    if isinstance(obj, dict):
        return {k: _no_wall(v) for k, v in obj.items() if k not in ("wall_s", "paths_simulated")}
    if isinstance(obj, list):
        return [_no_wall(v) for v in obj]
    return obj


def _assert_close(a, b, where="gains.json"):
    """Equal structure and text, numbers equal to float32 rounding (the tuner's minibatch is
    split over the ranks, so its sums run in another order)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_close(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_close(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-4, abs=1e-9), where
    else:
        assert a == b, where


@pytest.mark.slow
def test_torchrun_cfc_tune_equals_one_process(tmp_path):
    """Minibatches, checks and the held-out verification split over 2 ranks; the gains file is the
    same (its numbers to float32 rounding: the minibatch's sums run per rank)."""
    args = ["--preset", "paper-example-1", "--iterations", "1", "--paths", "4", "--horizon", "0.1", "--check-every",
            "1", "--check-paths", "40", "--verify-paths", "60", "--verify-batch", "20", "--no-progress", "--no-compile"]
    one = subprocess.run([sys.executable, "-c", TUNE_MAIN, *args, "--out", str(tmp_path / "one")], env=_env(),
                         capture_output=True, text=True, timeout=LAUNCH_TIMEOUT, check=False)
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                          "--no-python", sys.executable, "-c", TUNE_MAIN, *args, "--out", str(tmp_path / "two")],
                         env=_env(), capture_output=True, text=True, timeout=LAUNCH_TIMEOUT, check=False)
    assert one.returncode in (0, 3) and two.returncode == 0, two.stderr[-3000:]
    assert two.stdout.replace(str(tmp_path / "two"), "OUT") == one.stdout.replace(str(tmp_path / "one"), "OUT")
    a, b = (json.loads((tmp_path / n / "gains.json").read_text()) for n in ("one", "two"))
    for d in (a, b):
        d.pop("command"), d.pop("argv")
    _assert_close(_no_wall(a), _no_wall(b))
    assert [r["paths_simulated"] for r in a["history"]] == [4] and [r["paths_simulated"] for r in b["history"]] == [2]
    assert len(list((tmp_path / "two" / "ledger").iterdir())) >= 1
