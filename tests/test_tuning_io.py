"""tuning.io and tuning.report: atomic writes, JSON-safe payloads, checkpoints, the table."""

import json
import math
import os
import stat

import pytest
import torch

from tuning.io import (
    CheckpointError,
    atomic_write_bytes,
    atomic_write_text,
    jsonable,
    load_checkpoint,
    read_json,
    remove_stale_temps,
    save_checkpoint,
    write_csv,
    write_json,
)
from tuning.report import comparison_table, gains_table
from tuning.verify import VerificationReport


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "sub" / "f.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two"
    assert [q.name for q in p.parent.iterdir()] == ["f.txt"]


def test_interrupted_write_keeps_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "f.json"
    write_json(p, {"a": 1})

    def boom(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr("tuning.io.os.replace", boom)
    with pytest.raises(KeyboardInterrupt):
        write_json(p, {"a": 2})
    assert read_json(p) == {"a": 1}
    assert [q.name for q in tmp_path.iterdir()] == ["f.json"]


def test_a_write_fsyncs_the_file_and_then_its_folder(tmp_path, monkeypatch):
    synced = []
    real = os.fsync

    def fsync(fd):
        synced.append("dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    atomic_write_text(tmp_path / "new" / "f.txt", "x")
    # the new folder's entry in tmp_path, then the file's data, then the rename in the folder
    assert synced == ["dir", "file", "dir"]
    synced.clear()
    atomic_write_text(tmp_path / "new" / "f.txt", "y")
    assert synced == ["file", "dir"]


def test_the_file_mode_follows_the_umask_without_setting_it(tmp_path, monkeypatch):
    mask = 0o027
    old = os.umask(mask)  # the test sets it; atomic writes must only read its effect
    try:
        def no_umask(*args):
            raise AssertionError("atomic_write_bytes changed the process umask")

        monkeypatch.setattr(os, "umask", no_umask)
        atomic_write_bytes(tmp_path / "f.bin", b"1")
        monkeypatch.undo()
        assert stat.S_IMODE(os.stat(tmp_path / "f.bin").st_mode) == 0o666 & ~mask
    finally:
        os.umask(old)


def test_stale_temps_of_a_killed_write_are_removed(tmp_path, monkeypatch):
    p = tmp_path / "checkpoint.pt"
    atomic_write_bytes(p, b"old")

    class Killed(BaseException):  # like SIGKILL between the temp file and the rename: no cleanup runs
        pass

    def die(*args):
        raise Killed

    monkeypatch.setattr(os, "replace", die)
    monkeypatch.setattr(os, "unlink", die)
    with pytest.raises(Killed):
        atomic_write_bytes(p, b"new")
    monkeypatch.undo()
    (tmp_path / ".hidden.tmp").write_text("a user's file, not ours")
    temps = sorted(q.name for q in tmp_path.iterdir() if q.name.startswith(".checkpoint.pt."))
    assert len(temps) == 1 and p.read_bytes() == b"old"
    assert [q.name for q in remove_stale_temps(tmp_path)] == temps
    assert sorted(q.name for q in tmp_path.iterdir()) == [".hidden.tmp", "checkpoint.pt"]


@pytest.mark.parametrize("content", [b"", b"not a checkpoint", b"PK\x03\x04 truncated zip"])
def test_an_unreadable_checkpoint_is_a_checkpoint_error(tmp_path, content):
    p = tmp_path / "checkpoint.pt"
    p.write_bytes(content)
    with pytest.raises(CheckpointError, match="checkpoint.pt is not a readable checkpoint.*delete it"):
        load_checkpoint(p)
    with pytest.raises(CheckpointError, match="cannot read the checkpoint"):
        load_checkpoint(tmp_path)
    save_checkpoint(p, [1, 2])  # a list, not a dict
    with pytest.raises(CheckpointError, match="holds a list"):
        load_checkpoint(p)


def test_a_checkpoint_cut_in_half_names_the_file_and_the_fix(tmp_path):
    # torch's file reader answers a cut-short archive of this size with OSError(EINVAL), "Invalid argument"
    p = tmp_path / "checkpoint.pt"
    save_checkpoint(p, {"theta": torch.arange(3000.0), "history": [{"cost": 1.0}] * 20})
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError) as exc:
        load_checkpoint(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p} is not a readable checkpoint (cut short or damaged, {len(data) // 2} bytes: "), msg
    assert msg.endswith("; delete it to start afresh, or pick a new --out"), msg
    with pytest.raises(CheckpointError, match=f"{tmp_path}: cannot read the checkpoint .*pick a new --out"):
        load_checkpoint(tmp_path)


def test_jsonable_and_csv(tmp_path):
    data = {"t": torch.tensor([1.0, 2.0]), "inf": math.inf, "dtype": torch.float32, "tup": (1, 2)}
    out = jsonable(data)
    assert out == {"t": [1.0, 2.0], "inf": "inf", "dtype": "float32", "tup": [1, 2]}
    json.dumps(out, allow_nan=False)
    write_csv(tmp_path / "h.csv", [{"a": 1, "b": None}, {"a": 2, "c": 3.5}])
    assert (tmp_path / "h.csv").read_text().splitlines() == ["a,b,c", "1,,", "2,,3.5"]


def test_checkpoint_round_trip(tmp_path):
    state = {"theta": torch.arange(3.0), "history": [{"cost": 1.0}], "best": None, "name": "x"}
    save_checkpoint(tmp_path / "c.pt", state)
    back = load_checkpoint(tmp_path / "c.pt")
    assert torch.equal(back["theta"], state["theta"]) and back["history"] == state["history"]


def _report(k, n, verified):
    return VerificationReport(
        verified=verified, paths=n, violations=k, failed=0, violation_fraction=k / n, upper=0.5, level=1e-3,
        confidence=0.95, confidence_effective=0.95, looks=1, reason="r",
        metrics={"rms_e": 0.2, "rms_e_late": 0.1, "max_abs_e": 0.5, "rms_u": 30.0, "failed_fraction": 0.0},
        bridge_expected_extra=None, seeds=[500_000, 500_001], batch=10, t_final=30.0, dt=1e-3, dtype="float64",
        role="verify")


def test_comparison_table():
    text = comparison_table({"paper": _report(19, 20, False), "tuned": _report(0, 20, True)})
    lines = text.splitlines()
    assert "paper" in lines[0] and "tuned" in lines[0]
    assert any(line.startswith("violating paths") and "19/20" in line and "0/20" in line for line in lines)
    assert any(line.startswith("verified") and line.rstrip().endswith("yes") for line in lines)
    assert "seeds 500000..500001" in lines[-1]
    g = gains_table({"tuned": {"c": [1.0, 2.0], "a": [1, 1], "gamma": [1, 1], "sigma": [1, 1], "zeta": 3.0,
                               "zeta_m": None}})
    assert "default" in g and "[1, 2]" in g
