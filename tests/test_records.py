"""tuning.records: the typed records of a run read every shipped file and a checkpoint of format 0, and write them back."""

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch

from tuning import cli
from tuning.checks import CheckEntry
from tuning.io import load_checkpoint
from tuning.records import (
    ARTIFACT_FORMAT,
    FrontierCheck,
    FrontierSkipped,
    IterationRecord,
    RandomSearchState,
    RunArtifact,
    Source,
    SourceKind,
    Stopped,
    StopReason,
    VerificationMetrics,
    frontier_from_dict,
)
from tuning.run import JobState
from tuning.verify import VerificationReport

ROOT = Path(__file__).resolve().parents[1]
RESULTS = sorted((ROOT / "examples" / "results").glob("*.json"))
DATA = ROOT / "tests" / "data" / "checkpoint_format0"
# The commands that wrote the checkpoints of DATA (with --out and, for the failing start, --start).
ARGS = ["--preset", "paper-example-1", "--iterations", "3", "--paths", "4", "--horizon", "0.2", "--check-every", "1",
        "--check-paths", "4", "--verify-paths", "8", "--verify-batch", "8", "--no-compile", "--frontier-checks", "2",
        "--random-search", "2"]


def _same(a, b):
    """Equal, keys in the same order at every level (what json.dumps writes)."""
    return json.dumps(a, sort_keys=False) == json.dumps(b, sort_keys=False)


@pytest.mark.parametrize("path", RESULTS, ids=[p.name for p in RESULTS])
def test_every_shipped_result_reads_into_records_and_back(path):
    data = json.loads(path.read_text())
    reports = []
    if isinstance(data, dict) and "history" in data:
        art = RunArtifact.from_dict(data)
        assert _same(art.to_dict(), data)  # the whole file, byte for byte as JSON
        # a file written before formats were numbered reads as format 0 and is written back without one
        assert art.format == data.get("format", 0) and ("format" in art.to_dict()) == ("format" in data)
        for raw, rec in zip(data["history"], art.history, strict=True):
            back = IterationRecord.from_dict(raw)
            assert back == rec and _same(back.to_dict(), raw)
            assert (rec.check is not None) == ("check_passed" in raw)
            if rec.check is not None:
                assert rec.check.passed == raw["check_passed"] and rec.check.score == raw["check_score"]
            assert rec.best_passing_score == raw.get("best_verified_score")
        for raw in data["tuning"].get("frontier") or []:
            f = FrontierCheck.from_dict(raw)
            assert _same(f.to_dict(), raw) and f.source.kind is SourceKind.FRONTIER
        assert Stopped.parse(data["tuning"]["stopped"]).reason in StopReason
        assert str(Stopped.parse(data["tuning"]["stopped"])) == data["tuning"]["stopped"]
        assert str(Source.parse(data["selected"])) == data["selected"]
        if data["random_search"] is not None:
            assert _same(RandomSearchState.from_dict(data["random_search"]).to_dict(), data["random_search"])
        reports = [data["verification"]] + [col["verification"] for col in data["comparison"].values()]
        for name, col in data["comparison"].items():
            assert _same(art.comparison[name].to_dict(), col)
        assert art.verification.metrics.rms_e_late == data["verification"]["metrics"]["rms_e_late"]
    elif isinstance(data, dict) and "verifications" in data:
        reports = data["verifications"]
    for raw in reports:
        rep = VerificationReport.from_dict(raw)
        assert _same(rep.to_dict(), raw)
        assert isinstance(rep.metrics, VerificationMetrics)
        assert _same(VerificationMetrics.from_dict(raw["metrics"]).to_dict(), raw["metrics"])
        assert rep.metrics["rms_e"] == rep.metrics.rms_e == raw["metrics"]["rms_e"]


def test_shipped_results_have_run_artifacts():
    # the parametrised test above reads these as RunArtifacts; make sure it has some to read, of
    # both formats
    formats = [json.loads(p.read_text()).get("format", 0) for p in RESULTS if "history" in json.loads(p.read_text())]
    assert len(formats) >= 5 and {0, ARTIFACT_FORMAT} <= set(formats)


def test_sources_and_stop_reasons_are_typed():
    for s in (Source.start(), Source.of_iteration(17), Source.fallback("tuned gains scored worse than the start"),
              Source.frontier(2, 0.75, Source.start(), Source.of_iteration(4)), Source.candidate(3, 10)):
        assert Source.parse(str(s)) == s
    assert Source.parse("iteration 17").iteration == 17 and not Source.parse("iteration 17").is_start
    assert Source.parse("start").is_start and Source.parse("start (fallback: x)").is_start
    assert Source.parse("start (fallback: x)").kind is SourceKind.FALLBACK
    assert str(Source.frontier(1, 0.5, "start", "iteration 1")) == "frontier check 1: κ = 0.5 from start towards iteration 1"
    assert Source.parse("my gains").kind is SourceKind.OTHER
    for st in (Stopped(StopReason.COMPLETED, 40), Stopped(StopReason.EARLY_STOP, 20)):
        assert Stopped.parse(str(st)) == st
    assert str(Stopped(StopReason.COMPLETED, 3)) == "completed 3 iterations"
    with pytest.raises(ValueError, match="stop reason"):
        Stopped.parse("gave up")


def test_an_iteration_record_writes_the_history_columns_in_their_order():
    entry = CheckEntry(passed=False, violations=1, paths=8, score=0.2, rms_e_late=0.1, peak=1.2,
                       first_violation_s=0.3)
    rec = IterationRecord(iteration=4, columns={"noise_seed": 7, "cost": 1.5, "violation_fraction": 0.25},
                          check=entry, backtracked_to=2, wall_s=0.5, best_passing_score=None, best_iteration=0)
    d = rec.to_dict()
    assert list(d)[:4] == ["iteration", "noise_seed", "cost", "violation_fraction"]
    assert list(d)[-4:] == ["backtracked_to", "wall_s", "best_verified_score", "best_iteration"]
    assert d["check_passed"] is False and "check_first_violation_s" not in d
    assert rec.check.first_violation_s is None  # as the columns hold it: a record read back is the same
    assert IterationRecord.from_dict(d) == rec and rec["cost"] == 1.5 and "check_score" in rec
    late = IterationRecord(iteration=4, columns={"cost": 1.5}, check=entry, wall_s=0.5, check_after_loop=True)
    assert list(late.to_dict())[-1] == "check_power" and IterationRecord.from_dict(late.to_dict()) == late
    bare = IterationRecord(iteration=1, columns={"cost": 1.0}, wall_s=0.1)
    assert bare.check is None and not any(k.startswith("check_") for k in bare.to_dict())


def test_frontier_markers_and_failed_iterates_are_typed():
    assert frontier_from_dict({"skipped": "no iterate passed its check"}) == FrontierSkipped("no iterate passed its check")
    assert frontier_from_dict(None) is None
    b = frontier_from_dict({"theta_safe": torch.zeros(2), "theta_unsafe": torch.ones(2), "safe": "start",
                            "unsafe": "iteration 3", "lo": 0.5, "hi": 1.0, "done": 1})
    assert b.midpoint == 0.75 and b.unsafe == Source.of_iteration(3) and b.to_dict()["unsafe"] == "iteration 3"


def test_a_newer_artifact_format_is_refused():
    data = json.loads(next(p for p in RESULTS if p.name == "paper_example_1_tuned.json").read_text())
    assert RunArtifact.from_dict({**data, "format": ARTIFACT_FORMAT}).to_dict()["format"] == ARTIFACT_FORMAT
    with pytest.raises(ValueError, match="newer than this version reads"):
        RunArtifact.from_dict({**data, "format": ARTIFACT_FORMAT + 1})
    with pytest.raises(ValueError, match="lacks"):
        RunArtifact.from_dict({"gains": data["gains"]})


@pytest.mark.parametrize("name", ["auto_start_iteration2.pt", "failing_start_iteration2.pt", "auto_start_done.pt"])
def test_format0_checkpoints_load(name):
    raw = load_checkpoint(DATA / name)
    assert "format" not in raw  # written before checkpoints carried a format number
    st = JobState.from_dict(raw)
    again = JobState.from_dict(st.to_dict())
    assert st.to_dict()["format"] == 1 and again.phase == st.phase and again.final == st.final
    if st.final is not None:
        assert st.final.format == 0 and st.final.exit_code == 3 and st.random_search is not None
        assert st.final.history[-1].iteration == 3


@pytest.mark.slow
def test_a_format0_checkpoint_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    shutil.copy(DATA / "failing_start_iteration2.pt", out / "checkpoint.pt")
    before = load_checkpoint(out / "checkpoint.pt")["tuner"]["history"]
    argv = [*ARGS, "--start", str(DATA / "failing_start.json"), "--no-progress", "--out", str(out), "--resume"]
    assert cli.tune_main(argv) == 3
    err = capsys.readouterr().err
    assert f"resuming at iteration 3 of 3 from {out / 'checkpoint.pt'}" in err
    data = json.loads((out / "gains.json").read_text())
    assert data["format"] == ARTIFACT_FORMAT and len(data["history"]) == 3
    assert [{k: v for k, v in h.items()} for h in data["history"][:2]] == before
    assert data["tuning"]["stopped"] == "completed 3 iterations"
    assert load_checkpoint(out / "checkpoint.pt")["format"] == 1
    # the finished run of format 0 reprints its result
    done = tmp_path / "done"
    done.mkdir()
    shutil.copy(DATA / "auto_start_done.pt", done / "checkpoint.pt")
    assert cli.tune_main([*ARGS, "--no-progress", "--no-plots", "--out", str(done), "--resume"]) == 3
    captured = capsys.readouterr()
    assert "NOT VERIFIED" in captured.out and "is finished" in captured.err


def test_random_search_rows_and_method_checks_write_their_json_rows():
    from tuning.random_search import RandomSearchResult
    from tuning.records import CandidateCheck, MethodCheck, RandomSearchRecord, ScreenedCandidate

    entry = CheckEntry(passed=True, violations=0, paths=8, score=0.2, rms_e_late=0.1, peak=0.9, first_violation_s=None)
    cand = ScreenedCandidate(index=3, cost=1.5, violation_fraction=0.25, gains={"c_1": 2.0, "zeta": 0.3})
    assert list(cand.to_dict()) == ["index", "cost", "violation_fraction", "c_1", "zeta"] and cand["zeta"] == 0.3
    check = CandidateCheck(index=3, check=entry)
    assert check.to_dict() == {"index": 3, **entry.to_dict()} and check["score"] == 0.2
    result = RandomSearchResult(gains=cfc_torch_gains(), passed_check=True, source="candidate 4 of 6",
                                candidates=[cand], checks=[check], paths_each=2, budget_path_steps=120, wall_s=0.5)
    st = RandomSearchState.of(result, gains={"c": [1.0]})
    # one field list: the state's fields are the record's, in its order, then its layout
    assert [f.name for f in dataclasses.fields(st)] == [f.name for f in dataclasses.fields(RandomSearchRecord)] + ["layout"]
    assert st.candidates == [cand.to_dict()] and st.checks == [check.to_dict()] and st.paths_each == 2
    assert _same(RandomSearchState.from_dict(st.to_dict()).to_dict(), st.to_dict())
    tuner = MethodCheck(check=entry, source="iteration 2")
    assert tuner.to_dict() == {**entry.to_dict(), "source": "iteration 2"}
    base = MethodCheck(check=entry, source="candidate 1", spent=10, barrier_onset=0.8, penalty_scale=1.0,
                       minibatch_cost=2.5)
    assert list(base.to_dict())[-5:] == ["source", "spent", "barrier_onset", "penalty_scale", "minibatch_cost"]
    assert base["spent"] == 10


def test_a_newer_format_is_refused_with_the_files_message():
    from tuning.records import file_format
    from tuning.run import RunError

    assert file_format({}, 1, "x {fmt}", "fix") == 0 and file_format({"format": 1}, 1, "x {fmt}", "fix") == 1
    with pytest.raises(RunError, match=r"^the checkpoint is of format 2, newer than this version reads \(1\); update "
                                       r"the package, or pick a new --out$"):
        JobState.from_dict({"format": 2, "job": {}})
    with pytest.raises(ValueError, match=r"^gains.json format 'x' is newer than this version reads \(1\); update the "
                                         r"package$"):
        RunArtifact.from_dict({"format": "x"})


def cfc_torch_gains():
    import cfc_torch

    return cfc_torch.presets.PRESETS["paper-example-1"]().paper_gains
