"""tuning.cli.progress on a fake stream and a fake clock: the bar's lines, its ETA and the phase lines."""

from __future__ import annotations

import io
import types

import pytest

from tuning.cli import progress as P
from tuning.records import PhaseNote


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def clock(monkeypatch):
    """The module's clock, set by hand: clock.now = 12.0."""
    fake = types.SimpleNamespace(now=0.0)
    monkeypatch.setattr(P, "time", types.SimpleNamespace(perf_counter=lambda: fake.now))
    return fake


def test_plain_lines_when_not_a_terminal_with_the_rate_from_the_start(clock):
    out = io.StringIO()
    bar = P.Progress(4, label="verify", stream=out)
    assert not bar.tty
    for done, now in ((1, 2.0), (2, 4.0), (4, 8.0)):
        clock.now = now
        bar.update(done, "batch" if done == 2 else "")
    bar.close()
    assert out.getvalue().splitlines() == [
        "verify [######------------------] 1/4  25% ETA 0:06",
        "verify [############------------] 2/4  50% ETA 0:04 | batch",
        "verify [########################] 4/4 100% ETA 0:00",
    ]
    assert out.getvalue().endswith("\n") and "\r" not in out.getvalue()


def test_a_compiling_first_step_is_left_out_of_the_rate(clock):
    out = io.StringIO()
    bar = P.Progress(3, label="tune", stream=out, compiling=True)
    clock.now = 40.0  # the first step holds a 40 s compile
    bar.update(1)
    clock.now = 42.0
    bar.update(2)
    clock.now = 44.0
    bar.update(3)
    lines = out.getvalue().splitlines()
    assert lines[0].endswith("1/3  33% ETA (timing)")
    assert lines[1].endswith("2/3  67% ETA 0:02")  # 2 s per step since the first, not (42 / 2) s
    assert lines[2].endswith("3/3 100% ETA 0:00")


def test_a_compiling_bar_that_ends_at_its_first_update_says_zero(clock):
    out = io.StringIO()
    bar = P.Progress(1, label="check", stream=out, compiling=True)
    clock.now = 50.0
    bar.update(1)
    assert out.getvalue() == "check [########################] 1/1 100% ETA 0:00\n"


def test_a_resumed_run_measures_its_rate_from_where_it_resumed(clock):
    out = io.StringIO()
    bar = P.Progress(10, label="tune", stream=out)
    clock.now = 3.0
    bar.update(6)  # resumed at 5 done: one step in 3 s, four to go
    assert out.getvalue().splitlines() == ["tune [##############----------] 6/10  60% ETA 0:12"]


def test_eta_over_an_hour_reads_hours(clock):
    out = io.StringIO()
    bar = P.Progress(10_000, label="verify", stream=out)
    clock.now = 2.0
    bar.update(1)
    assert out.getvalue().rstrip().endswith("1/10000   0% ETA 5:33:18")  # 2 s x 9999


def test_on_a_terminal_the_bar_is_rewritten_in_place_and_lines_go_below_it(clock):
    out = _Tty()
    console = P.Console(out)
    bar = P.Progress(2, label="verify", console=console)
    assert bar.tty and bar.stream is out
    clock.now = 1.0
    bar.update(1)
    assert out.getvalue() == "\r\x1b[2Kverify [############------------] 1/2  50% ETA 0:01"
    console.line("check: 2 candidates")  # a line while the bar is shown starts below it
    clock.now = 2.0
    bar.update(2)  # the final state ends its line
    bar.close()  # nothing more: the line is ended
    assert out.getvalue() == ("\r\x1b[2Kverify [############------------] 1/2  50% ETA 0:01\n"
                              "check: 2 candidates\n"
                              "\r\x1b[2Kverify [########################] 2/2 100% ETA 0:00\n")


def test_closing_a_bar_left_part_way_ends_its_line_once(clock):
    out = _Tty()
    bar = P.Progress(5, label="tune", stream=out)
    clock.now = 1.0
    bar.update(2)
    bar.close()
    bar.close()
    assert out.getvalue().count("\n") == 1 and out.getvalue().endswith("ETA 0:03\n")


def test_a_phase_of_nothing_to_do_writes_one_line_and_closes(clock):
    for stream in (io.StringIO(), _Tty()):
        bar = P.Progress(0, label="random search", stream=stream)
        bar.update(0)
        bar.close()
        text = stream.getvalue()
        assert text.endswith("\n") and text.count("\n") == 1 and "random search [" in text
        assert "ETA" in text and "--:--" not in text


def test_a_disabled_bar_writes_nothing(clock):
    out = _Tty()
    bar = P.Progress(3, label="tune", stream=out, enabled=False)
    bar.update(1)
    bar.update(3)
    bar.close()
    assert out.getvalue() == ""


def test_the_console_keeps_the_time_of_its_last_write(clock):
    clock.now = 5.0
    console = P.Console(io.StringIO())
    assert console.last == 5.0 and not console.tty
    clock.now = 9.0
    console.bar("x")
    assert console.last == 9.0
    clock.now = 11.0
    console.end_bar()  # no bar on screen (not a terminal): nothing written, the time stays
    assert console.last == 9.0 and console.stream.getvalue() == "x\n"


def test_a_stream_without_isatty_is_not_a_terminal():
    class Bare:
        def __init__(self):
            self.parts = []

        def write(self, s):
            self.parts.append(s)

        def flush(self):
            pass

    c = P.Console(Bare())
    c.bar("a")
    assert not c.tty and c.stream.parts == ["a\n"]


@pytest.mark.parametrize("note, line", [
    (PhaseNote(phase="tune", doing="300 iterations of 200 paths", expect_s=200.0),
     "tune: 300 iterations of 200 paths; expect about 3 min"),
    (PhaseNote(phase="verification", doing="2 designs on 12000 paths", expect_s=40.0, compiling=True),
     "verification: 2 designs on 12000 paths; expect about 40 s (+ compiling first, 30-70 s)"),
    (PhaseNote(phase="check", doing="4 candidates", expect_s=None), "check: 4 candidates; duration unknown"),
    (PhaseNote(phase="check", doing="4 candidates", expect_s=None, compiling=True),
     "check: 4 candidates; duration unknown (+ compiling first, 30-70 s)"),
    (PhaseNote(phase="figures", doing="already drawn", expect_s=0.0), "figures: already drawn"),
    (PhaseNote(phase="resume", doing="resuming at iteration 120 of 300", expect_s=90.0),
     "resuming at iteration 120 of 300"),
    (PhaseNote(phase="frontier", doing="5 levels", expect_s=3 * 3600.0), "frontier: 5 levels; expect about 3.0 h"),
])
def test_phase_line(note, line):
    assert P.phase_line(note) == line


def test_durations_as_clock_and_words():
    assert [P._hms(s) for s in (0.0, 59.4, 61.0, 3599.6, 3600.0, 7322.0)] == [
        "0:00", "0:59", "1:01", "1:00:00", "1:00:00", "2:02:02"]
    assert P._hms(float("inf")) == P._hms(float("nan")) == "--:--"
    assert [P._hms_words(s) for s in (0.4, 59.0, 60.0, 65.2, 3725.0)] == ["0 s", "59 s", "1 min 00 s", "1 min 05 s",
                                                                         "62 min 05 s"]
