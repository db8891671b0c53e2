"""The up-front checks the commands share, run before anything long: outputs and threads.

Each raises ConfigError (a ValueError) naming the option, the value and a fix; the commands
answer it with exit code 2. The scenario's and the gains' bounds are checked by the library
(tuning.job.feasible_scenario, tuning.job.check_gains_bounds), as part of the inputs.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from ..config import ConfigError
from ..job import check_int

__all__ = ["check_out", "check_output_file", "check_threads", "check_writable"]


def check_threads(threads: int | None) -> None:
    """--threads: an integer >= 1 (None: the command's default)."""
    check_int("--threads", threads)


def _first_existing(path: Path) -> Path:
    at = path
    while not at.exists() and at.parent != at:
        at = at.parent
    return at


def check_writable(flag: str, path: Path, folder: Path) -> None:
    """Refuse an output path whose folder cannot be made or written."""
    at = _first_existing(folder)
    if not at.is_dir():
        raise ConfigError(f"{flag} {path}: {at} is a file, so no folder can be made there; give another path")
    try:
        tempfile.TemporaryFile(dir=at).close()
    except OSError as exc:
        raise ConfigError(f"{flag} {path}: cannot write in {at} ({exc.strerror}); give a writable folder") from exc


def check_out(out: Path) -> None:
    """cfc-tune's --out: a folder (new, or the run's to continue) that can be written."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: an existing file, not a folder; give a folder (a new one, or the folder "
                          "of the run to continue with --resume)")
    check_writable("--out", out, out)


def check_output_file(flag: str, path: Path | None, example: str) -> None:
    """An output file (--json, --plot): not a folder, in a folder that can be written (None: not asked for)."""
    if path is None:
        return
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: an existing folder; give a file name, e.g. {path / example}")
    check_writable(flag, path, path.parent)
