"""The designer's barrier bounds kb_i(t) as a table of sines, with an optional population.

    kb_i(t) = offset_i + Σ_k amplitude_ik sin(omega_ik t + phase_ik),   k̇b_i(t) = Σ_k amplitude_ik omega_ik cos(...)

kb_i bounds ξ_i through K_i = kb_i⁴ − ξ_i⁴ (SPEC §3.1). It is a design function of the
controller, not the plant's constraint kc_i (SPEC §9), so `Gains.kb` may carry one: it then
replaces the scenario's kb for that design. ``offset`` and ``amplitude`` are the design
parameters (differentiable tensors, shapes (n,) and (n, K), or (P, n) and (P, n, K) for P
candidates); ``omega`` and ``phase`` (n, K) are fixed and shared by a population.

The sampled-loop edge (SPEC §9): the term −(1/4) ξ_i K_i of (39), (53) is a linear gain of about
kb_i⁴/4 on ξ_i, and with the control held over a step dt explicit Euler on a gain g needs
|1 − dt·g| < 1, i.e. dt·kb_i⁴/4 < 2. `sampled_loop_limit` gives the largest kb_i(t) that keeps
dt·kb_i⁴/4 at or below a fraction of that edge; the tuner's box for kb stays under it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from ._errors import GainsError
from .signals import Signal, SumOfSines

__all__ = ["BarrierBounds", "sampled_loop_limit", "EULER_EDGE"]

#: dt·kb⁴/4 at which explicit Euler on the linear gain kb⁴/4 loses stability (|1 − dt·g| = 1).
EULER_EDGE = 2.0


def sampled_loop_limit(dt: float, fraction: float = 0.75) -> float:
    """The largest kb with dt·kb⁴/4 <= fraction · EULER_EDGE: (4 · fraction · 2 / dt)^(1/4).

    At dt = 1e-3 and the default fraction 0.75 (gain·dt <= 1.5): 8.80.
    """
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise GainsError(f"dt = {dt!r}; give the step in seconds, > 0")
    if not (0 < fraction <= 1):
        raise GainsError(f"fraction = {fraction!r}; give a fraction of the explicit-Euler edge in (0, 1]")
    return (4.0 * fraction * EULER_EDGE / dt) ** 0.25


def _tensor(name: str, value: Any) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        t = value if value.is_floating_point() else value.to(torch.float64)
    else:
        try:
            t = torch.as_tensor(value, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise GainsError(f"kb.{name} = {value!r} is not numeric; give numbers (one per channel)") from exc
    with torch.no_grad():
        if not bool(torch.isfinite(t).all()):
            raise GainsError(f"kb.{name} = {t.tolist()} has non-finite entries; give finite numbers")
    return t


@dataclass(frozen=True, kw_only=True, eq=False)
class BarrierBounds:
    """kb_i(t) = offset_i + Σ_k amplitude_ik sin(omega_ik t + phase_ik) (module docstring).

    Attributes:
        offset: (n,) or (P, n).
        amplitude: (n, K) or (P, n, K); a 1-d value of n entries means one sine per channel.
        omega, phase: (n, K) (phase default 0), shared by every candidate of a population.
    """

    offset: torch.Tensor
    amplitude: torch.Tensor
    omega: torch.Tensor
    phase: torch.Tensor | None = None

    def __post_init__(self) -> None:
        off = _tensor("offset", self.offset)
        if off.dim() not in (1, 2):
            raise GainsError(f"kb.offset has shape {tuple(off.shape)}; expected (n,) or (P, n)")
        n = off.shape[-1]
        omega = _tensor("omega", self.omega)
        if omega.dim() == 1:
            omega = omega.reshape(n, 1) if omega.numel() == n else omega
        if omega.dim() != 2 or omega.shape[0] != n:
            raise GainsError(f"kb.omega has shape {tuple(omega.shape)}; expected ({n}, K) (or {n} values)")
        K = omega.shape[1]
        phase = torch.zeros_like(omega) if self.phase is None else _tensor("phase", self.phase)
        phase = phase.reshape(n, K) if phase.numel() == n * K else phase
        if tuple(phase.shape) != (n, K):
            raise GainsError(f"kb.phase has shape {tuple(phase.shape)}; expected ({n}, {K}) like omega")
        amp = _tensor("amplitude", self.amplitude)
        lead = off.shape[:-1]
        if tuple(amp.shape) in ((*lead, n), (n,)) and K == 1:
            amp = amp.unsqueeze(-1)
        if tuple(amp.shape) not in ((*lead, n, K), (n, K)):
            raise GainsError(f"kb.amplitude has shape {tuple(amp.shape)}; expected {(*lead, n, K)} (n channels, "
                             f"K = {K} sine terms like omega)")
        amp = amp.expand(*lead, n, K)
        object.__setattr__(self, "offset", off)
        object.__setattr__(self, "amplitude", amp)
        object.__setattr__(self, "omega", omega.detach())
        object.__setattr__(self, "phase", phase.detach())

    # ------------------------------------------------------------------ shape
    @property
    def n(self) -> int:
        return self.offset.shape[-1]

    @property
    def terms(self) -> int:
        """K, the sine terms per channel."""
        return self.omega.shape[1]

    @property
    def population(self) -> int | None:
        return self.offset.shape[0] if self.offset.dim() == 2 else None

    # ------------------------------------------------------------------ values
    def value(self, t: torch.Tensor) -> torch.Tensor:
        """kb at times t (T,): shape (T, n), or (T, P, n) for a population."""
        arg = self.omega * t.to(torch.float64).reshape(-1, *([1] * self.offset.dim()), 1) + self.phase
        return self.offset.to(torch.float64) + (self.amplitude.to(torch.float64) * torch.sin(arg)).sum(-1)

    def minimum(self, t_final: float, points: int = 20001) -> torch.Tensor:
        """Smallest kb_i on [0, t_final] per channel, on a fine grid: (n,) or (P, n); no gradient.

        Exact for one sine per channel whose trough falls on the grid; else within the grid's
        resolution (20,001 points).
        """
        with torch.no_grad():
            t = torch.linspace(0.0, float(t_final), points, dtype=torch.float64)
            return self.value(t).amin(dim=0)

    def maximum(self, t_final: float, points: int = 20001) -> torch.Tensor:
        """Largest kb_i on [0, t_final]: (n,) or (P, n); no gradient (grid as in `minimum`)."""
        with torch.no_grad():
            t = torch.linspace(0.0, float(t_final), points, dtype=torch.float64)
            return self.value(t).amax(dim=0)

    def scaled(self, scale: torch.Tensor) -> BarrierBounds:
        """offset and amplitude times a positive scale per channel: (n,) or (P, n) -> same shape rules.

        kb_i(t) -> s_i kb_i(t): every bound keeps its sign and its zeros, and B_i = ξ_i k̇b_i/kb_i
        is unchanged. Differentiable in `scale`.
        """
        if self.population is not None:
            raise GainsError("BarrierBounds.scaled needs bounds without a population dimension")
        return BarrierBounds(offset=scale * self.offset, amplitude=scale.unsqueeze(-1) * self.amplitude,
                             omega=self.omega, phase=self.phase)

    def select(self, index: int) -> BarrierBounds:
        if self.population is None:
            raise GainsError("BarrierBounds.select needs a population dimension")
        return BarrierBounds(offset=self.offset[index], amplitude=self.amplitude[index], omega=self.omega,
                             phase=self.phase)

    def to(self, *, dtype: torch.dtype, device: torch.device | str) -> tuple[torch.Tensor, torch.Tensor]:
        """(offset, amplitude) as (P', n) and (P', n, K) tensors in dtype on device, differentiable."""
        p = self.population or 1
        off = self.offset.to(dtype=dtype, device=device).reshape(-1, self.n).expand(p, self.n)
        amp = self.amplitude.to(dtype=dtype, device=device).reshape(-1, self.n, self.terms).expand(
            p, self.n, self.terms)
        return off, amp

    # ------------------------------------------------------------------ conversions
    @classmethod
    def from_signal(cls, signal: Signal) -> BarrierBounds:
        """The table of a SumOfSines (e.g. a scenario's kb)."""
        if not isinstance(signal, SumOfSines):
            raise GainsError(f"kb is a {type(signal).__name__}; tabulated barrier bounds (Gains.kb, kb tuning) need "
                             "a sum of sines (cfc_torch.sines / SumOfSines, or [scenario.kb] in TOML)")
        return cls(offset=signal.offset, amplitude=signal.amplitude, omega=signal.omega, phase=signal.phase)

    def to_signal(self) -> SumOfSines:
        if self.population is not None:
            raise GainsError("BarrierBounds.to_signal needs bounds without a population dimension")
        return SumOfSines(offset=self.offset.detach(), amplitude=self.amplitude.detach(), omega=self.omega,
                          phase=self.phase)

    def to_dict(self) -> dict[str, Any]:
        """The form of TOML's [scenario.kb]: offset (n), amplitude/omega/phase (n values, or n lists)."""
        if self.population is not None:
            raise GainsError("BarrierBounds.to_dict needs bounds without a population dimension")

        def cols(t: torch.Tensor) -> list:
            rows = t.detach().cpu().tolist()
            return [r[0] for r in rows] if self.terms == 1 else rows

        return {"offset": self.offset.detach().cpu().tolist(), "amplitude": cols(self.amplitude),
                "omega": cols(self.omega), "phase": cols(self.phase)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], n: int | None = None) -> BarrierBounds:
        """The inverse of to_dict (phase optional); n, if given, is checked."""
        if not isinstance(data, Mapping):
            raise GainsError(f"gains kb = {data!r}; give a table with offset, amplitude, omega (and phase)")
        unknown = sorted(set(data) - {"offset", "amplitude", "omega", "phase"})
        missing = [k for k in ("offset", "amplitude", "omega") if k not in data]
        if unknown or missing:
            raise GainsError(f"gains kb has {'unknown keys ' + str(unknown) if unknown else ''}"
                             f"{'; ' if unknown and missing else ''}{'missing keys ' + str(missing) if missing else ''}; "
                             "it takes offset, amplitude, omega and optionally phase, as [scenario.kb] in TOML")
        kb = cls(offset=data["offset"], amplitude=data["amplitude"], omega=data["omega"], phase=data.get("phase"))
        if kb.population is not None:
            raise GainsError(f"gains kb.offset = {data['offset']!r}; give one value per channel")
        if n is not None and kb.n != n:
            raise GainsError(f"gains kb has {kb.n} channels; the gains have n = {n}")
        return kb

    @staticmethod
    def stack(bounds: Sequence[BarrierBounds]) -> BarrierBounds:
        """One population from bounds without one. Sine terms are united per channel (a candidate
        without a term has amplitude 0 there), so candidates may have different omega or phase."""
        if not bounds:
            raise GainsError("BarrierBounds.stack needs at least one candidate")
        n = bounds[0].n
        if any(b.n != n or b.population is not None for b in bounds):
            raise GainsError("BarrierBounds.stack needs candidates with the same n and no population dimension")
        terms: list[list[tuple[float, float]]] = [[] for _ in range(n)]
        for b in bounds:
            for i in range(n):
                for om, ph in zip(b.omega[i].tolist(), b.phase[i].tolist(), strict=True):
                    if (om, ph) not in terms[i]:
                        terms[i].append((om, ph))
        K = max(len(t) for t in terms)
        omega = torch.zeros(n, K, dtype=torch.float64)
        phase = torch.zeros(n, K, dtype=torch.float64)
        for i in range(n):
            for k, (om, ph) in enumerate(terms[i]):
                omega[i, k], phase[i, k] = om, ph
        amps = []
        for b in bounds:
            cols = [[None] * K for _ in range(n)]
            for i in range(n):
                for j, (om, ph) in enumerate(zip(b.omega[i].tolist(), b.phase[i].tolist(), strict=True)):
                    k, a = terms[i].index((om, ph)), b.amplitude[i, j].to(torch.float64)
                    cols[i][k] = a if cols[i][k] is None else cols[i][k] + a
            zero = torch.zeros((), dtype=torch.float64)
            amps.append(torch.stack([torch.stack([c if c is not None else zero for c in row]) for row in cols]))
        offset = torch.stack([b.offset.to(torch.float64) for b in bounds])
        return BarrierBounds(offset=offset, amplitude=torch.stack(amps), omega=omega, phase=phase)
