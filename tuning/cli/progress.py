"""The progress bar of the commands, on stderr."""

from __future__ import annotations

import math
import sys
import time
from typing import TextIO

__all__ = ["Progress"]


class Progress:
    """A one-line progress bar with ETA on a stream (stderr); plain lines when not a terminal."""

    def __init__(self, total: int, *, label: str, stream: TextIO | None = None, enabled: bool = True) -> None:
        self.total, self.label, self.enabled = max(total, 1), label, enabled
        self.stream = sys.stderr if stream is None else stream
        self.t0 = time.perf_counter()
        self.start_done: int | None = None  # set by the first update (a resumed run starts part-way)
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def update(self, done: int, info: str = "") -> None:
        if not self.enabled:
            return
        if self.start_done is None:
            self.start_done = max(0, done - 1)
        frac = min(1.0, done / self.total)
        elapsed = time.perf_counter() - self.t0
        rate_n = done - self.start_done
        eta = elapsed / rate_n * (self.total - done) if rate_n > 0 else math.nan
        width = 24
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        line = f"{self.label} [{bar}] {done}/{self.total} {100 * frac:3.0f}% ETA {_hms(eta)}" + (
            f" | {info}" if info else "")
        if self.tty:
            self.stream.write("\r\x1b[2K" + line)
            if done >= self.total:
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _hms(s: float) -> str:
    if not math.isfinite(s):
        return "--:--"
    s = round(s)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"
