"""Atomic, durable writes (temp file in the same folder, fsync, os.replace, fsync of the folder)
and tuner checkpoints.

A reader never sees a half-written file: a write interrupted at any point (Ctrl-C, SIGKILL,
power loss after the call returned) leaves either the previous version or the new one, never
a mix. A write killed before its rename leaves a hidden temp file `.NAME.*.tmp` next to the
target; `remove_stale_temps` deletes those (cfc-tune does it when it resumes a run).

Nothing here changes process-wide state: the temp file is created with mode 0o666 and the
kernel applies the process's umask, as for any new file (the umask is never set and reset).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import secrets
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "CheckpointError",
    "atomic_write_bytes",
    "atomic_write_text",
    "jsonable",
    "load_checkpoint",
    "read_json",
    "remove_stale_temps",
    "save_checkpoint",
    "write_csv",
    "write_json",
]

_TMP_SUFFIX = ".tmp"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read (truncated, not a checkpoint, unreadable)."""


def _fsync_dir(folder: Path) -> None:
    """Make a rename or a new entry in `folder` durable (a no-op where folders cannot be opened)."""
    flags = getattr(os, "O_DIRECTORY", None)
    if flags is None:  # Windows: folders are not opened for fsync
        return
    fd = os.open(folder, os.O_RDONLY | flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _make_dirs(folder: Path) -> None:
    """mkdir -p, with every new entry made durable in its parent."""
    missing = []
    at = folder
    while not at.exists():
        missing.append(at)
        if at.parent == at:
            break
        at = at.parent
    for d in reversed(missing):
        d.mkdir(exist_ok=True)
        _fsync_dir(d.parent)


def _open_temp(path: Path) -> tuple[int, Path]:
    """A new, empty temp file next to `path`, opened for writing; mode 0o666 minus the umask."""
    for _ in range(100):
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}{_TMP_SUFFIX}")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temp file name next to {path}")


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write data to path atomically and durably.

    The bytes go to a same-folder temp file, which is fsynced, renamed over `path`
    (os.replace, atomic on POSIX and Windows), and the folder is fsynced so that the rename
    survives a power loss. Missing parent folders are created.
    """
    path = Path(path)
    _make_dirs(path.parent)
    fd, tmp = _open_temp(path)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def remove_stale_temps(folder: str | os.PathLike) -> list[Path]:
    """Delete the temp files that killed writes left in `folder`; returns their paths.

    Only names of the form `.NAME.<12 hex digits>.tmp` that atomic_write_bytes makes are
    touched. Call it only when no other process writes to the folder.
    """
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        name = p.name
        if not (name.startswith(".") and name.endswith(_TMP_SUFFIX)):
            continue
        token = name[: -len(_TMP_SUFFIX)].rsplit(".", 1)[-1]
        if len(token) == 12 and all(ch in "0123456789abcdef" for ch in token) and p.is_file():
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def jsonable(obj: Any) -> Any:
    """Plain JSON types: tensors -> lists, tuples -> lists, non-finite floats -> strings."""
    if isinstance(obj, torch.Tensor):
        return jsonable(obj.detach().cpu().tolist())
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)  # JSON has no inf/nan; "inf" reads back unambiguously
    if isinstance(obj, torch.dtype):
        return str(obj).replace("torch.", "")
    if isinstance(obj, str):
        return str(obj)  # plain str (e.g. torch.__version__ is a str subclass)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


def write_json(path: str | os.PathLike, data: Any) -> None:
    atomic_write_text(path, json.dumps(jsonable(data), indent=2, allow_nan=False) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def write_csv(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]]) -> None:
    """Rows of flat dicts -> CSV; the columns are the union of keys, in first-seen order."""
    rows = list(rows)
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
    atomic_write_text(path, buf.getvalue())


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> None:
    """torch.save to a buffer, then an atomic write: a save killed at any point keeps the previous checkpoint."""
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The inverse of save_checkpoint; weights_only (no arbitrary code from the file).

    Raises CheckpointError naming the file and a fix when it cannot be read or is not a
    checkpoint (e.g. cut short by a copy or a full disk).
    """
    try:
        data = Path(path).read_bytes()  # the file first: torch reports a cut-short file as an OSError
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read the checkpoint ({exc.strerror or exc}); make it readable, or "
                              "delete it to start afresh, or pick a new --out") from exc
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated or foreign file: torch raises RuntimeError, UnpicklingError, OSError ...
        first = str(exc).split(". ")[0].splitlines()[0][:100] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path} is not a readable checkpoint (cut short or damaged, {len(data)} bytes: "
                              f"{first}); delete it to start afresh, or pick a new --out") from exc
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} holds a {type(state).__name__}, not a checkpoint; delete it or pick a new --out")
    return state
