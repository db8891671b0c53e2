"""A per-batch ledger of a verification: finished batches survive a crash or a restart.

`tuning.verify.verify_population` appends, batch by batch and in batch order, the summaries
it folds (counts, float sums, maxima, the largest worst ratios: everything the report is
computed from); a rerun with the same ledger folds the recorded batches instead of
simulating them and then goes on, so it ends with the report an uninterrupted run gives
(floats are written with Python's shortest round-trip repr, so they read back bit for bit).

File format (JSON Lines, one object a line):

    {"cfc_verification_ledger": 1, "key": {...}}     the header: what determines the numbers
    {"batch": 0, "seed": ..., "active": [...], "engine": ..., "parts": {...}}
    {"batch": 1, ...}

The header is written atomically (temp file + rename); each batch is one appended line,
flushed and fsynced. A line cut short by a crash has no newline and is dropped (and cut off
the file) when the ledger is opened again: a batch is in the ledger whole or not at all.

A ledger is keyed by everything that determines its numbers (scenario, candidates' gains,
seeds, paths, batch, horizon, dt, dtype, bridge, compile, early stopping, versions); opening
one written for another verification raises LedgerError naming the fields that differ.

`ledgers_in(folder)` makes every held-out verification (role "verify") in its `with` block
keep a ledger in `folder`, one file per key (cfc-tune's OUT/ledger/).
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

import cfc_torch
from cfc_torch import Design, Scenario

from . import fingerprint
from .io import atomic_write_text

__all__ = ["FORMAT", "Ledger", "LedgerError", "current_folder", "key_id", "ledgers_in", "path_in",
           "scenario_fingerprint", "verification_key"]

FORMAT = 1
_FOLDER: contextvars.ContextVar[Path | None] = contextvars.ContextVar("cfc_ledger_folder", default=None)


class LedgerError(ValueError):
    """A ledger that belongs to another verification, or cannot be read."""


# ---------------------------------------------------------------------------- keys
def scenario_fingerprint(scenario: Scenario) -> str:
    """sha256 of the scenario's content (tuning.fingerprint: signals, dead zone, plant source, ...)."""
    text = json.dumps(fingerprint.content(scenario), sort_keys=True, allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def verification_key(scenario: Scenario, candidates: list[Design], settings: Any, *, t_final: float,
                     dt: float) -> dict[str, Any]:
    """What determines a verification's per-batch numbers (settings: a VerificationSettings)."""
    s = settings
    key = {
        "scenario": scenario.name, "scenario_sha256": scenario_fingerprint(scenario),
        "candidates": [d.to_dict() for d in candidates],
        "seed": s.seed, "role": s.role, "paths": s.paths, "batch": s.batch, "t_final": float(t_final),
        "dt": float(dt), "dtype": s.dtype, "brownian_bridge": s.brownian_bridge, "compile": s.compile,
        "early_stop": s.early_stop, "level": s.level, "confidence": s.confidence, "looks": s.looks,
        "cvar_beta": s.cvar_beta,
        **({"precision": "screened", "screen_margin": s.screen_margin} if s.screened else {}),
        "versions": {"cfc_torch": str(cfc_torch.__version__), "torch": str(torch.__version__)},
    }
    return json.loads(json.dumps(key))  # tuples -> lists: compares equal to a key read back


def key_id(key: dict[str, Any]) -> str:
    """16 hex digits of the key's sha256."""
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode("utf-8")).hexdigest()[:16]


# ---------------------------------------------------------------------------- the file
class Ledger:
    """An open ledger: `records` read back, `append(record)` for each batch folded after them."""

    def __init__(self, path: Path, key: dict[str, Any], records: list[dict[str, Any]]) -> None:
        self.path, self.key, self.records = path, key, records

    @classmethod
    def open(cls, path: str | os.PathLike, key: dict[str, Any]) -> Ledger:
        """Open (or create) the ledger at `path` for `key`; LedgerError if it belongs to another key."""
        path = Path(path)
        if not path.exists():
            try:
                atomic_write_text(path, json.dumps({"cfc_verification_ledger": FORMAT, "key": key}) + "\n")
            except OSError as exc:
                raise LedgerError(f"ledger {path}: cannot create it ({exc.strerror}); give a writable path") from exc
            return cls(path, key, [])
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise LedgerError(f"ledger {path}: cannot read it ({exc.strerror}); give another ledger path") from exc
        lines = raw.split(b"\n")
        whole, torn = lines[:-1], lines[-1]  # the last piece has no newline: empty, or cut short by a crash
        try:
            header = json.loads(whole[0]) if whole else None
        except ValueError:
            header = None
        if not isinstance(header, dict) or header.get("cfc_verification_ledger") != FORMAT:
            raise LedgerError(f"ledger {path} is not a verification ledger (format {FORMAT}); "
                              "give another ledger path, or delete the file to start afresh")
        old = header.get("key", {})
        if old != key:
            diff = sorted(k for k in set(key) | set(old) if old.get(k) != key.get(k))
            raise LedgerError(f"ledger {path} belongs to another verification (differs in {', '.join(diff)}); "
                              "rerun with the original settings, give another ledger path, or delete the file")
        records = []
        for i, line in enumerate(whole[1:]):
            try:
                rec = json.loads(line)
            except ValueError as exc:
                raise LedgerError(f"ledger {path}: line {i + 2} does not parse ({exc}); delete the file") from exc
            if rec.get("batch") != i:
                raise LedgerError(f"ledger {path}: line {i + 2} holds batch {rec.get('batch')!r}, expected {i}; "
                                  "delete the file")
            records.append(rec)
        if torn:
            with open(path, "r+b") as fh:  # drop the half-written batch
                fh.truncate(len(raw) - len(torn))
        return cls(path, key, records)

    def append(self, record: dict[str, Any]) -> None:
        """Append one batch's record (its "batch" must be the next index) and make it durable."""
        if record.get("batch") != len(self.records):
            raise LedgerError(f"ledger {self.path}: batch {record.get('batch')!r} appended after "
                              f"{len(self.records)} batches")
        line = json.dumps(record, allow_nan=True) + "\n"
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        self.records.append(record)


# ---------------------------------------------------------------------------- cfc-tune's folder
@contextlib.contextmanager
def ledgers_in(folder: str | os.PathLike) -> Iterator[Path]:
    """Within the block, held-out verifications without a ledger of their own keep one in folder."""
    token = _FOLDER.set(Path(folder))
    try:
        yield Path(folder)
    finally:
        _FOLDER.reset(token)


def current_folder() -> Path | None:
    """The folder set by the innermost `ledgers_in`, or None."""
    return _FOLDER.get()


def path_in(folder: Path, key: dict[str, Any]) -> Path:
    """The ledger file of `key` in a `ledgers_in` folder: verify-<16 hex digits of its hash>.jsonl."""
    return folder / f"verify-{key_id(key)}.jsonl"
