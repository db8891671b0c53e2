"""Time-varying signals with known derivatives: references x_d(t) and bounds kc_i(t), kb_i(t).

A signal has `value(t)` and `rate(t)` for a time grid ``t`` of shape (T,), both returning
shape (T, n), and `minimum(t_final)` giving the smallest value on [0, t_final] per channel
with the time it is reached (used to refuse infeasible bounds, SPEC §7).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from ._errors import ScenarioError

__all__ = ["Signal", "SumOfSines", "sines", "constant", "FunctionSignal"]


class Signal:
    """Interface of a vector signal of n channels (a reference has n = 1)."""

    n: int

    def value(self, t: torch.Tensor) -> torch.Tensor:  # (T,) -> (T, n)
        raise NotImplementedError

    def rate(self, t: torch.Tensor) -> torch.Tensor:  # (T,) -> (T, n)
        raise NotImplementedError

    def minimum(self, t_final: float) -> tuple[list[float], list[float]]:
        """Per channel: (min value on [0, t_final], a time where it is reached).

        The default samples a fine grid (20,001 points); analytic signals override it.
        """
        t = torch.linspace(0.0, t_final, 20001, dtype=torch.float64)
        v = self.value(t)
        vmin, idx = v.min(dim=0)
        return vmin.tolist(), t[idx].tolist()


def _vec(name: str, value: float | Sequence[float] | torch.Tensor, n: int | None = None) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=torch.float64)
    if t.dim() == 0:
        t = t.reshape(1) if n is None else t.expand(n).clone()
    if not bool(torch.isfinite(t).all()):
        raise ScenarioError(f"{name} = {t.tolist()} has non-finite entries; give finite numbers")
    return t


@dataclass(frozen=True, eq=False)
class SumOfSines(Signal):
    """s_i(t) = offset_i + Σ_k amplitude_ik sin(omega_ik t + phase_ik).

    Args:
        offset: shape (n,).
        amplitude, omega, phase: shape (n, K) (K sine terms per channel).
    """

    offset: torch.Tensor
    amplitude: torch.Tensor
    omega: torch.Tensor
    phase: torch.Tensor

    def __post_init__(self) -> None:
        off = _vec("offset", self.offset)
        n = off.shape[0]
        arrs = {}
        for name in ("amplitude", "omega", "phase"):
            a = _vec(name, getattr(self, name), n)
            if a.dim() == 1:
                a = a.reshape(n, -1) if a.shape[0] % n == 0 else a.reshape(1, -1).expand(n, -1)
            if a.shape[0] != n:
                raise ScenarioError(f"SumOfSines.{name} has shape {tuple(a.shape)}; expected ({n}, K)")
            arrs[name] = a
        k = {a.shape[1] for a in arrs.values()}
        if len(k) != 1:
            raise ScenarioError(f"SumOfSines amplitude/omega/phase disagree on the number of terms: {sorted(k)}")
        object.__setattr__(self, "offset", off)
        for name, a in arrs.items():
            object.__setattr__(self, name, a)

    @property
    def n(self) -> int:  # type: ignore[override]
        return self.offset.shape[0]

    def _arg(self, t: torch.Tensor) -> torch.Tensor:
        tt = t.to(torch.float64).reshape(-1, 1, 1)
        return self.omega * tt + self.phase  # (T, n, K)

    def value(self, t: torch.Tensor) -> torch.Tensor:
        return self.offset + (self.amplitude * torch.sin(self._arg(t))).sum(-1)

    def rate(self, t: torch.Tensor) -> torch.Tensor:
        return (self.amplitude * self.omega * torch.cos(self._arg(t))).sum(-1)

    def minimum(self, t_final: float) -> tuple[list[float], list[float]]:
        if self.amplitude.shape[1] != 1:
            return super().minimum(t_final)
        # One term: the minimum is at an endpoint or at a trough of the sine inside [0, T].
        mins, times = [], []
        for i in range(self.n):
            a, w, p = (float(x[i, 0]) for x in (self.amplitude, self.omega, self.phase))
            cands = [0.0, float(t_final)]
            if a != 0.0 and w != 0.0:
                trough = -math.pi / 2 if a > 0 else math.pi / 2  # where a sin(.) = -|a|
                period = 2 * math.pi / abs(w)
                first = ((trough - p) / w) % period  # troughs at (trough - p)/w + k period
                if first <= t_final:
                    cands.append(first)
            vals = [float(self.offset[i]) + a * math.sin(w * tc + p) for tc in cands]
            j = min(range(len(vals)), key=vals.__getitem__)
            mins.append(vals[j])
            times.append(cands[j])
        return mins, times


def sines(offset: Sequence[float], amplitude: Sequence[float], omega: Sequence[float],
          phase: Sequence[float] | float = 0.0) -> SumOfSines:
    """n channels, one sine each: s_i(t) = offset_i + amplitude_i sin(omega_i t + phase_i)."""
    off = torch.as_tensor(offset, dtype=torch.float64).reshape(-1)
    n = off.shape[0]
    ph = torch.as_tensor(phase, dtype=torch.float64).reshape(-1)
    if ph.numel() == 1:
        ph = ph.expand(n)
    return SumOfSines(
        offset=off,
        amplitude=torch.as_tensor(amplitude, dtype=torch.float64).reshape(n, 1),
        omega=torch.as_tensor(omega, dtype=torch.float64).reshape(n, 1),
        phase=ph.reshape(n, 1),
    )


def constant(values: Sequence[float]) -> SumOfSines:
    """Constant signal (zero rate)."""
    v = list(values)
    return sines(v, [0.0] * len(v), [0.0] * len(v))


@dataclass(frozen=True, eq=False)
class FunctionSignal(Signal):
    """A user signal from torch callables.

    Args:
        value_fn: t (T,) float64 -> (T, n).
        rate_fn: t (T,) float64 -> (T, n), the time derivative of value_fn.
        n: number of channels.
    """

    value_fn: Callable[[torch.Tensor], torch.Tensor]
    rate_fn: Callable[[torch.Tensor], torch.Tensor]
    n: int  # type: ignore[misc]

    def __post_init__(self) -> None:
        t = torch.linspace(0.0, 1.0, 3, dtype=torch.float64)
        for name in ("value_fn", "rate_fn"):
            out = getattr(self, name)(t)
            if not isinstance(out, torch.Tensor) or tuple(out.shape) != (3, self.n):
                shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
                raise ScenarioError(
                    f"FunctionSignal.{name} returned {shape} for t of shape (3,); expected a tensor of shape (3, {self.n})"
                )

    def value(self, t: torch.Tensor) -> torch.Tensor:
        return self.value_fn(t.to(torch.float64))

    def rate(self, t: torch.Tensor) -> torch.Tensor:
        return self.rate_fn(t.to(torch.float64))
