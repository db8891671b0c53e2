"""tuning.ledger.Ledger: batches kept across a crash, a torn last line dropped, a foreign or
damaged file refused with what to do."""

import json

import pytest

from tuning.ledger import FORMAT, Ledger, LedgerError

KEY = {"scenario": "ex1", "seed": 3, "batch": 4}


def _rec(i: int) -> dict:
    return {"batch": i, "k": i, "W": [0.5, float("nan")]}


def test_records_come_back_after_a_reopen_in_batch_order(tmp_path):
    path = tmp_path / "ledger.jsonl"
    book = Ledger.open(path, KEY)
    assert book.records == []
    for i in range(3):
        book.append(_rec(i))
    again = Ledger.open(path, KEY)
    assert [r["batch"] for r in again.records] == [0, 1, 2] and again.records[1]["k"] == 1
    assert json.loads(path.read_text().splitlines()[0]) == {"cfc_verification_ledger": FORMAT, "key": KEY}
    again.append(_rec(3))  # a reopened ledger goes on where it stopped
    assert len(Ledger.open(path, KEY).records) == 4


def test_a_half_written_last_batch_is_dropped_and_the_file_repaired(tmp_path):
    path = tmp_path / "ledger.jsonl"
    book = Ledger.open(path, KEY)
    book.append(_rec(0))
    whole = path.read_bytes()
    path.write_bytes(whole + b'{"batch": 1, "k"')  # killed while writing batch 1
    again = Ledger.open(path, KEY)
    assert [r["batch"] for r in again.records] == [0]
    assert path.read_bytes() == whole  # the torn piece is gone: the next append starts a clean line
    again.append(_rec(1))
    assert [r["batch"] for r in Ledger.open(path, KEY).records] == [0, 1]


def test_an_append_out_of_order_is_refused(tmp_path):
    book = Ledger.open(tmp_path / "ledger.jsonl", KEY)
    with pytest.raises(LedgerError, match="batch 1 appended after 0 batches"):
        book.append(_rec(1))


@pytest.mark.parametrize("content, message", [
    (b"not json\n", "is not a verification ledger"),
    (json.dumps({"cfc_verification_ledger": FORMAT, "key": {**KEY, "seed": 4}}).encode() + b"\n",
     "belongs to another verification \\(differs in seed\\)"),
    (json.dumps({"cfc_verification_ledger": FORMAT, "key": KEY}).encode() + b"\n{broken\n",
     "line 2 does not parse"),
    (json.dumps({"cfc_verification_ledger": FORMAT, "key": KEY}).encode() + b'\n{"batch": 5}\n',
     "line 2 holds batch 5, expected 0"),
])
def test_a_foreign_or_damaged_file_is_refused_with_a_fix(tmp_path, content, message):
    path = tmp_path / "ledger.jsonl"
    path.write_bytes(content)
    with pytest.raises(LedgerError, match=message) as err:
        Ledger.open(path, KEY)
    assert "delete the file" in str(err.value) or "rerun with the original settings" in str(err.value)
