"""What the commands say on stderr while they run: phase lines, progress bars and a heartbeat.

- `Console`: every line and bar of a command goes through it (one lock, the time of the last
  write), so that a bar, a phase line and the heartbeat never interleave.
- `Progress`: a one-line bar with ETA (plain lines when stderr is not a terminal). Its rate
  leaves out the first step when that step compiles: the ETA is measured from the second
  update on, and reads "ETA (timing)" until then.
- `Heartbeat`: a line at least every `interval` seconds while nothing else is written, saying
  what is running and for how long (a compile, a long check or verification batch).
- `phase_line`: the line that announces a phase (tuning.records.PhaseNote): what it does and how
  long it expects to take.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import TextIO

from ..eta import COMPILE_S, say_duration
from ..records import PhaseNote

__all__ = ["Console", "Heartbeat", "Progress", "phase_line"]


class Console:
    """The stderr of a command: lines and a bar line, under one lock, with the time of the last write."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.lock = threading.Lock()
        self.last = time.perf_counter()
        self._bar_shown = False  # a bar is on the terminal's current line

    def line(self, text: str) -> None:
        """A line of its own (below a bar that is on screen)."""
        with self.lock:
            if self._bar_shown:
                self.stream.write("\n")
                self._bar_shown = False
            self.stream.write(text + "\n")
            self._flush()

    def bar(self, text: str, final: bool = False) -> None:
        """A bar: rewritten in place on a terminal (a newline once `final`), a line otherwise."""
        with self.lock:
            if self.tty:
                self.stream.write("\r\x1b[2K" + text + ("\n" if final else ""))
                self._bar_shown = not final
            else:
                self.stream.write(text + "\n")
            self._flush()

    def end_bar(self) -> None:
        with self.lock:
            if self._bar_shown:
                self.stream.write("\n")
                self._bar_shown = False
                self._flush()

    def _flush(self) -> None:
        self.stream.flush()
        self.last = time.perf_counter()


class Progress:
    """A one-line progress bar with ETA on a stream (stderr); plain lines when not a terminal.

    Args:
        total: the count at the end.  label: the bar's name.
        stream: where to write (default stderr); or `console`, shared with other writers.
        enabled: False: write nothing.
        compiling: the first step compiles: leave it out of the rate.
    """

    def __init__(self, total: int, *, label: str, stream: TextIO | None = None, enabled: bool = True,
                 console: Console | None = None, compiling: bool = False) -> None:
        self.total, self.label, self.enabled = max(total, 1), label, enabled
        self.console = console if console is not None else Console(stream)
        self.stream = self.console.stream
        self.tty = self.console.tty
        self.compiling = compiling
        self.t0 = time.perf_counter()
        self.start_done: int | None = None  # set by the first update (a resumed run starts part-way)
        self._anchor: tuple[float, int] | None = None  # (time, count) the rate is measured from

    def update(self, done: int, info: str = "") -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.start_done is None:
            self.start_done = max(0, done - 1)
            if not self.compiling:
                self._anchor = (self.t0, self.start_done)
        if self._anchor is None and done > 0:
            self._anchor = (now, done)  # compiling: the rate starts after the first step, whose time holds the compile
        frac = min(1.0, done / self.total)
        eta_txt = "ETA (timing)"
        if self._anchor is not None:
            t_a, d_a = self._anchor
            n = done - d_a
            if n > 0:
                eta_txt = f"ETA {_hms((now - t_a) / n * (self.total - done))}"
            elif done >= self.total:
                eta_txt = f"ETA {_hms(0.0)}"
        width = 24
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        line = f"{self.label} [{bar}] {done}/{self.total} {100 * frac:3.0f}% {eta_txt}" + (f" | {info}" if info else "")
        self.console.bar(line, final=done >= self.total)

    def close(self) -> None:
        if self.enabled:
            self.console.end_bar()


class Heartbeat:
    """A line on the console at least every `interval` seconds while nothing else is written.

    `doing(text)` says what runs now (e.g. "verification: batch 2 of 12"); the line reads
    "... <text>: 1 min 05 s so far". A daemon thread; `stop()` ends it.
    """

    def __init__(self, console: Console, interval: float = 25.0) -> None:
        self.console, self.interval = console, interval
        self._what, self._since = "starting", time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cfc-heartbeat", daemon=True)
        self._thread.start()

    def doing(self, text: str) -> None:
        self._what, self._since = text, time.perf_counter()

    def compiled(self) -> None:
        """The first step of the phase has run: its compiling is over (the clock keeps running)."""
        self._what = self._what.removesuffix(COMPILING_FIRST)

    def _run(self) -> None:
        while not self._stop.wait(1.0):
            now = time.perf_counter()
            if now - self.console.last >= self.interval:
                self.console.line(f"  ... {self._what}: {_hms_words(now - self._since)} so far")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


#: What the heartbeat adds to a phase that compiles before its first step.
COMPILING_FIRST = " (compiling first)"


def phase_line(note: PhaseNote) -> str:
    """The line announcing a phase: '<phase>: <what it does>; expect about 3 min (+ compiling, 30-70 s)'."""
    if note.phase == "resume" or (note.expect_s == 0.0 and not note.compiling):
        return note.doing if note.phase == "resume" else f"{note.phase}: {note.doing}"
    expect = f"expect {say_duration(note.expect_s)}" if note.expect_s is not None else "duration unknown"
    if note.compiling:
        expect += f" (+ compiling first, {COMPILE_S[0]}-{COMPILE_S[1]} s)"
    return f"{note.phase}: {note.doing}; {expect}"


def _hms(s: float) -> str:
    if not math.isfinite(s):
        return "--:--"
    s = round(s)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def _hms_words(s: float) -> str:
    s = round(s)
    return f"{s} s" if s < 60 else f"{s // 60} min {s % 60:02d} s"
