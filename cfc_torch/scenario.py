"""A scenario: plant + reference + constraints + barrier bounds + dead zone + initial state."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from ._errors import InfeasibleScenarioError, ScenarioError
from .deadzone import DeadZone
from .filters import CommandFilter, LevantFilter
from .fuzzy import FuzzyBasis
from .gains import Gains
from .laws import ControllerOptions
from .plant import Plant
from .signals import Signal
from .variants import ControllerVariant

__all__ = ["Scenario", "InitialState"]


def _vec(owner: str, name: str, value: Sequence[float] | torch.Tensor, size: int) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
    if t.numel() == 1 and size != 1:
        t = t.expand(size).clone()
    if t.numel() != size:
        raise ScenarioError(f"{owner}.{name} has {t.numel()} entries {t.tolist()}; expected {size}")
    if not bool(torch.isfinite(t).all()):
        raise ScenarioError(f"{owner}.{name} = {t.tolist()} has non-finite entries")
    return t


@dataclass(frozen=True, kw_only=True, eq=False)
class InitialState:
    """Initial values (SPEC §4 state order). Shapes: x, r, theta (n,); w, zeta2 (n-1,).

    w are the filter outputs w_2..w_n (the tables give 0; Lemma 5's w_i(0) = α_{i-1}(0) is not
    used by the presets, erratum E6); zeta2 the filter states ζ_{i,2}; theta the estimates θ̂_i.
    """

    x: torch.Tensor
    theta: torch.Tensor
    r: torch.Tensor
    w: torch.Tensor | None = None
    zeta2: torch.Tensor | None = None

    def resolved(self, n: int) -> InitialState:
        return InitialState(
            x=_vec("InitialState", "x", self.x, n),
            theta=_vec("InitialState", "theta", self.theta, n),
            r=_vec("InitialState", "r", self.r, n),
            w=_vec("InitialState", "w", 0.0 if self.w is None else self.w, n - 1),
            zeta2=_vec("InitialState", "zeta2", 0.0 if self.zeta2 is None else self.zeta2, n - 1),
        )


@dataclass(frozen=True, kw_only=True, eq=False)
class Scenario:
    """Everything but the gains and the noise.

    Attributes:
        plant: the plant of eq. (1).
        reference: x_d(t) with ẋ_d, a Signal with n = 1.
        kc: physical constraints |x_i| < kc_i(t), a Signal with n channels (must stay > 0).
        kb: barrier bounds on ξ_i, a Signal with n channels (design functions, must stay > 0).
        dead_zone: the actuator of eq. (2).
        initial: initial state.
        t_final, dt: default horizon and step (SPEC §8 E8: 30 s and 1e-3 s).
        command_filter: eq. (13) explicit (default), implicit, or first-order.
        fuzzy: the fuzzy basis (default 7 rules, centres -3..3).
        options: kb-rate sign and m̂ (SPEC §8).
        paper_gains: the gains printed in the paper, if any.
        allow_infeasible: run even if kc or kb reaches <= 0 on the horizon; the result then
            carries the warning. Presets that reproduce an infeasible paper example set it.
        name, notes: for reports.
    """

    plant: Plant
    reference: Signal
    kc: Signal
    kb: Signal
    dead_zone: DeadZone
    initial: InitialState
    t_final: float = 30.0
    dt: float = 1e-3
    command_filter: CommandFilter = field(default_factory=LevantFilter)
    fuzzy: FuzzyBasis = field(default_factory=FuzzyBasis)
    options: ControllerOptions = field(default_factory=ControllerOptions)
    paper_gains: Gains | None = None
    allow_infeasible: bool = False
    name: str = "scenario"
    notes: str = ""

    def __post_init__(self) -> None:
        n = self.plant.n
        if self.reference.n != 1:
            raise ScenarioError(f"Scenario.reference has {self.reference.n} channels; x_d is scalar (n = 1)")
        for name in ("kc", "kb"):
            if getattr(self, name).n != n:
                raise ScenarioError(f"Scenario.{name} has {getattr(self, name).n} channels; the plant has n = {n}")
        object.__setattr__(self, "initial", self.initial.resolved(n))
        for name in ("t_final", "dt"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ScenarioError(f"Scenario.{name} = {val!r}; it must be a finite number of seconds > 0")
        fuzzy_d = self.fuzzy.centres.shape[1] if self.fuzzy.centres.dim() == 2 else 4
        if fuzzy_d != 4:
            raise ScenarioError(f"Scenario.fuzzy has centres for {fuzzy_d} inputs; the laws feed 4 (x_i, w_i, ẇ_i, ξ_i)")
        self.plant.check(self.initial.x[None, :].expand(2, n).clone())
        if not self.options.compensation and bool((self.initial.r != 0).any()):
            raise ScenarioError(
                f"initial.r = {self.initial.r.tolist()} but options.compensation = False holds r ≡ 0; "
                "start r at 0 (initial=InitialState(..., r=[0.0] * n)) or keep compensation=True"
            )
        self._check_initial()

    @property
    def n(self) -> int:
        return self.plant.n

    def with_controller(self, *, command_filter: CommandFilter | None = None,
                        options: ControllerOptions | None = None,
                        variant: ControllerVariant | None | str = "keep") -> Scenario:
        """This scenario with another command filter, controller options and/or controller variant.

        ``variant``: a controller variant (`cfc_torch.variants`, e.g. IntegralAction()), None for
        the paper's structure, or "keep" (default) for the options' own. With
        ``options.compensation = False`` the compensation signals are held at r ≡ 0, so the
        initial r is set to 0 as well (the paper's comparison design, section V.A); every other
        field is kept.
        """
        command_filter = self.command_filter if command_filter is None else command_filter
        options = self.options if options is None else options
        if not (isinstance(variant, str) and variant == "keep"):
            options = dataclasses.replace(options, variant=variant)
        initial = self.initial
        if not options.compensation:
            initial = dataclasses.replace(initial, r=torch.zeros(self.n, dtype=torch.float64))
        return dataclasses.replace(self, command_filter=command_filter, options=options, initial=initial)

    def _check_initial(self) -> None:
        t0 = torch.zeros(1, dtype=torch.float64)
        kc0, kb0 = self.kc.value(t0)[0], self.kb.value(t0)[0]
        x0 = self.initial.x
        for i in range(self.n):
            if kc0[i] > 0 and abs(float(x0[i])) >= float(kc0[i]):
                raise ScenarioError(
                    f"initial.x[{i}] = {float(x0[i])} is outside its constraint |x_{i + 1}| < kc_{i + 1}(0) = {float(kc0[i]):.6g}; "
                    "start inside the constraints"
                )
        w_full = torch.cat([self.reference.value(t0)[0], self.initial.w])
        xi0 = x0 - w_full - self.initial.r
        for i in range(self.n):
            if kb0[i] > 0 and abs(float(xi0[i])) >= float(kb0[i]):
                raise ScenarioError(
                    f"|ξ_{i + 1}(0)| = |x_{i + 1} - w_{i + 1} - r_{i + 1}| = {abs(float(xi0[i])):.6g} >= kb_{i + 1}(0) = {float(kb0[i]):.6g}: "
                    "the barrier starts crossed; change initial.x, initial.r or initial.w, or raise kb"
                )

    def feasibility(self, t_final: float | None = None) -> list[str]:
        """Reasons this scenario is infeasible on [0, t_final] (empty if feasible).

        kc_i(t) <= 0 means no trajectory can satisfy |x_i| < kc_i; kb_i(t) <= 0 makes the
        barrier K_i undefined.
        """
        t_final = self.t_final if t_final is None else t_final
        reasons = []
        for name in ("kc", "kb"):
            mins, times = getattr(self, name).minimum(t_final)
            for i, (m, tm) in enumerate(zip(mins, times, strict=True)):
                if m <= 0:
                    reasons.append(
                        f"{name}_{i + 1}(t) reaches {m:.3g} <= 0 at t = {tm:.4f} s (within [0, {t_final:g}] s): "
                        + ("no trajectory can satisfy |x| < kc there" if name == "kc" else "the barrier is undefined there")
                    )
        return reasons

    def require_feasible(self, t_final: float | None = None) -> list[str]:
        """Raise InfeasibleScenarioError unless allow_infeasible; return the reasons as warnings."""
        reasons = self.feasibility(t_final)
        if reasons and not self.allow_infeasible:
            raise InfeasibleScenarioError(
                f"scenario {self.name!r} is infeasible: " + "; ".join(reasons)
                + ". Fix the bounds, or pass allow_infeasible=True (dataclasses.replace) to simulate it anyway"
            )
        return reasons
