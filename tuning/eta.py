"""How long a phase of a job expects to take: a rough cost model, scaled by what this process measured.

The model gives the seconds of a simulation of `paths` paths and `steps` steps as
steps · (a + b · paths), with (a, b) per engine from the forward table of docs/performance.md
(a 2-core VM, one thread): eager float64 about 2 ms per step plus 0.8 µs per path-step,
compiled about 50 µs per step plus 0.23 µs (float64) or 0.12 µs (float32) per path-step; a
minibatch gradient costs `GRADIENT_FACTOR` forwards, plus one forward per central-difference
probe. Every timed phase (the first call of a compiled shape left out: compiling takes 30-70 s
on top and is said apart) updates a speed factor of this machine, measured seconds over the
model's, by which later expectations are scaled; forward and gradient work keep separate factors.

The factors and the compiled shapes seen are process-wide, like torch's compile cache.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Hashable

__all__ = ["COMPILE_S", "GRADIENT_FACTOR", "compiles", "expect", "measured", "model_seconds", "say_duration"]

#: The range a first compiled call of a shape takes (docs/performance.md, "Compiling").
COMPILE_S = (30, 70)
#: A minibatch gradient (forward and backward) in forwards of the same size.
GRADIENT_FACTOR = 3.0

_A_B = {  # seconds per step, seconds per path-step
    ("eager", "float64"): (2e-3, 0.8e-6),
    ("eager", "float32"): (2e-3, 0.7e-6),
    ("compiled", "float64"): (5e-5, 0.23e-6),
    ("compiled", "float32"): (5e-5, 0.12e-6),
}
_lock = threading.Lock()
_factor: dict[str, float] = {}
_seen: set[Hashable] = set()


def model_seconds(paths: int, steps: int, *, compiled: bool, dtype: str = "float64", forwards: float = 1.0) -> float:
    """The model's seconds (this machine's factor not applied) of `forwards` simulations of paths x steps."""
    a, b = _A_B[("compiled" if compiled else "eager", "float32" if dtype == "float32" else "float64")]
    return forwards * steps * (a + b * paths)


def expect(kind: str, model_s: float) -> float:
    """The expected seconds of work whose model time is `model_s`, scaled by the factor measured for `kind`."""
    with _lock:
        return model_s * _factor.get(kind, 1.0)


def measured(kind: str, model_s: float, seconds: float) -> None:
    """Record that work of model time `model_s` took `seconds` (no compiling in it)."""
    if not (model_s > 0 and seconds > 0 and math.isfinite(seconds)):
        return
    with _lock:
        ratio = seconds / model_s
        old = _factor.get(kind)
        _factor[kind] = ratio if old is None else math.sqrt(old * ratio)  # geometric mean with the previous


def compiles(compile: bool, key: Hashable) -> bool:
    """Whether a call of this shape compiles (compile asked for, and the shape not run before in this process);
    the shape counts as seen from here on."""
    if not compile:
        return False
    with _lock:
        new = key not in _seen
        _seen.add(key)
    return new


def say_duration(seconds: float | None) -> str:
    """'about 40 s', 'about 3 min', 'about 1.2 h'; 'unknown' for None."""
    if seconds is None or not math.isfinite(seconds):
        return "unknown"
    if seconds < 90:
        return f"about {max(1, round(seconds))} s"
    if seconds < 5400:
        return f"about {round(seconds / 60)} min"
    return f"about {seconds / 3600:.1f} h"
