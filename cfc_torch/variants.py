"""Controller variants: controllers of the paper's family that depart from section III.

In the paper's structure the fuzzy term of α_i, θ̂_i ξ_i³ S_i / (2 a_i² K_i) (eqs. 25, 39, 53),
vanishes with ξ_i³: it acts as one more proportional gain, and a drift that does not vanish
at ξ_i = 0 (example 1: f_1 + d_1 = 0.2 (x_2 + x_3) + cos x_2, about 0.63 on the loop) leaves a
steady tracking error of about mean(f_1 + d_1) / c_1 that no gain removes (docs/model.md,
"What limits tracking"). A variant adds terms that cancel such a drift, with state and
parameters of its own. Each is an explicit choice (`ControllerOptions.variant`, TOML
``[scenario.options] variant = "..."``); the default (None) is the paper's structure.

Every variant is a frozen dataclass of *static* settings (compiled into the step); its
*parameters* are fields of `cfc_torch.Gains` (tunable, with a population dimension):

=====================  ====================  ==========================================
variant                parameters (Gains)    state (rows of Result.eta)
=====================  ====================  ==========================================
IntegralAction         k_I  (scalar)         η  (1): integral of ξ_1
WeightVectorFuzzy      Gamma (n)             Ŵ_i ∈ R^N (n·N), channel-major
DisturbanceObserver    ell  (n)              p_i (n): observer states, d̂_i = p_i + ℓ_i x_i
=====================  ====================  ==========================================

The laws, with z_i, ξ_i, K_i, S_i, Φ_i, B_i as in `cfc_torch.laws` (a_i, θ̂_i, c_i, σ_i the
paper's) and α_i^P the paper's α_i (eqs. 25, 39; m̂ v for i = n, eq. 53):

IntegralAction (channel 1; U = ``limit``):
    α_1 = α_1^P − U tanh(η / U),     η̇ = k_I ξ_1 K_1 / kb_1⁴,     η(0) = 0
WeightVectorFuzzy (every channel; the norm term θ̂_i ξ_i³ S_i/(2 a_i² K_i) is replaced):
    α_i = α_i^P + θ̂_i ξ_i³ S_i/(2 a_i² K_i) − Ŵ_iᵀ Φ_i(X_i),
    Ŵ̇_i = Γ_i (ξ_i³ Φ_i(X_i) / K_i − σ_i Ŵ_i),   Ŵ_i(0) = 0,   θ̂̇_i = 0
DisturbanceObserver (every channel; the norm term is replaced, and ẇ_i, i >= 2, is fed forward):
    d̂_i = p_i + ℓ_i x_i,   ṗ_i = −ℓ_i (d̂_i + b_i),   b_i = x_{i+1} (i < n), m̂ v (i = n),
    α_i = α_i^P + θ̂_i ξ_i³ S_i/(2 a_i² K_i) − d̂_i + ẇ_i [i >= 2],   p_i(0) = −ℓ_i x_i(0),   θ̂̇_i = 0

All derivatives are evaluated at s_k and advanced by explicit Euler with the other states
(SPEC §4). The equations, where each departs from the paper and what is left of the barrier
argument are in docs/model.md ("Controller variants").
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import torch

from ._errors import ScenarioError

__all__ = ["ControllerVariant", "IntegralAction", "WeightVectorFuzzy", "DisturbanceObserver", "VariantParameter",
           "ChannelTerms", "VARIANTS", "PARAMETER_FIELDS", "variant_from_dict"]


class VariantParameter(NamedTuple):
    """A design parameter of a variant: a field of `Gains`.

    per_channel: n values (True) or one (False). start: the value a tuner starts from when the
    gains do not give one. box: (lo, hi) of the log-scaled search (the tuner's default).
    """

    name: str
    per_channel: bool
    start: float
    box: tuple[float, float]
    meaning: str


#: Every Gains field a variant may use, in the order they are packed.
PARAMETER_FIELDS = ("k_I", "Gamma", "ell")


class ChannelTerms(NamedTuple):
    """What a variant may read of channel i at step k (each broadcastable to the batch B).

    x: x_i; z: z_i = x_i − w_i; xi: ξ_i; K: K_i, sanitised (> 0); kb: kb_i(t_k); wdot: ẇ_i;
    fuzzy_in: the fuzzy inputs X_i = [x_i, w_i, ẇ_i, ξ_i] as four tensors.
    """

    x: torch.Tensor
    z: torch.Tensor
    xi: torch.Tensor
    K: torch.Tensor
    kb: torch.Tensor
    wdot: torch.Tensor
    fuzzy_in: tuple[torch.Tensor, ...]


class ControllerVariant:
    """Interface of a controller variant (see the module docstring for the laws).

    ``state`` and ``params`` arrive as lists of rows (each broadcastable to the batch); the
    variant's parameters come in `parameters` order, a per-channel one as n rows.
    """

    name: ClassVar[str]
    parameters: ClassVar[tuple[VariantParameter, ...]]
    #: True: the paper's norm term θ̂_i ξ_i³ S_i/(2 a_i² K_i) is left out of α_i and θ̂_i is held.
    replaces_norm_term: ClassVar[bool] = False

    def state_rows(self, n: int, rules: int) -> int:
        raise NotImplementedError

    def initial_state(self, n: int, rules: int, x0: torch.Tensor, params: dict[str, torch.Tensor]) -> torch.Tensor:
        """The variant's state at t = 0, shape (rows, P) (float64; params: (P, size) each)."""
        raise NotImplementedError

    def alpha_term(self, i: int, ch: ChannelTerms, state: list[torch.Tensor], params: list[torch.Tensor],
                   fuzzy) -> torch.Tensor | None:
        """The term added to α_i (to m̂ v for i = n), or None."""
        raise NotImplementedError

    def rates(self, chans: list[ChannelTerms], state: list[torch.Tensor], params: list[torch.Tensor],
              sigma: Sequence[torch.Tensor], chain: list[torch.Tensor], fuzzy) -> list[torch.Tensor]:
        """The derivative of every state row at s_k. chain[i]: b_i = x_{i+1} (i < n), m̂ v (i = n)."""
        raise NotImplementedError

    def to_dict(self) -> dict:
        """{"variant": name, **static settings}: the form of TOML and the gains file."""
        return {"variant": self.name, **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)}}

    def param_rows(self, n: int) -> list[tuple[str, int]]:
        """[(Gains field, rows)] in packing order."""
        return [(p.name, n if p.per_channel else 1) for p in self.parameters]

    def with_defaults(self, gains, n: int):
        """``gains`` (a cfc_torch.Gains) with every parameter of this variant it lacks set to its start value."""
        missing = {p.name: ([p.start] * n if p.per_channel else p.start) for p in self.parameters
                   if getattr(gains, p.name) is None}
        return dataclasses.replace(gains, **missing) if missing else gains


def _phi_rows(fuzzy, cols) -> list[torch.Tensor]:
    return fuzzy.phi_cols(cols)


@dataclass(frozen=True)
class IntegralAction(ControllerVariant):
    """Integral action on the first channel, with a bounded output and anti-windup at the barrier.

        α_1 = α_1^P − U tanh(η / U),     η̇ = k_I ξ_1 K_1 / kb_1⁴

    The integrator's rate fades to 0 as ξ_1 nears its barrier (K_1 / kb_1⁴ = 1 − (ξ_1/kb_1)⁴),
    so it does not wind up against it; its output is bounded by U, so that the barrier argument
    holds with a bounded extra term (docs/model.md).

    Args:
        limit: U > 0, the largest correction the integral adds to α_1 (default 5).
    """

    limit: float = 5.0
    name: ClassVar[str] = "integral-action"
    parameters: ClassVar[tuple[VariantParameter, ...]] = (
        VariantParameter("k_I", False, 2.0, (1e-3, 1e3), "integral gain k_I of the first channel (1/s)"),
    )

    def __post_init__(self) -> None:
        if not (isinstance(self.limit, (int, float)) and not isinstance(self.limit, bool)
                and math.isfinite(self.limit) and self.limit > 0):
            raise ScenarioError(f"IntegralAction.limit = {self.limit!r}; give the bound U > 0 of the integral's "
                                "correction to α_1 (default 5.0)")
        object.__setattr__(self, "limit", float(self.limit))

    def state_rows(self, n, rules):
        return 1

    def initial_state(self, n, rules, x0, params):
        P = params["k_I"].shape[0]
        return torch.zeros(1, P, dtype=torch.float64)

    def alpha_term(self, i, ch, state, params, fuzzy):
        if i != 0:
            return None
        U = self.limit
        return -U * torch.tanh(state[0] * (1.0 / U))

    def rates(self, chans, state, params, sigma, chain, fuzzy):
        ch = chans[0]
        kb2 = ch.kb * ch.kb
        return [params[0] * ch.xi * ch.K / (kb2 * kb2)]


@dataclass(frozen=True)
class WeightVectorFuzzy(ControllerVariant):
    """A weight vector Ŵ_i ∈ R^N on the fuzzy basis Φ_i in every channel, instead of the norm bound θ̂_i.

        α_i = α_i^P + θ̂_i ξ_i³ S_i/(2 a_i² K_i) − Ŵ_iᵀ Φ_i(X_i),   Ŵ̇_i = Γ_i (ξ_i³ Φ_i / K_i − σ_i Ŵ_i)

    Since Σ_l φ_l = 1, Ŵ_iᵀ Φ_i contains a constant: the approximator can cancel a drift that
    does not vanish at ξ_i = 0, which the norm term (∝ ξ_i³) cannot. The adaptation carries the
    gradient of the quartic barrier, ξ_i³/K_i (docs/model.md).
    """

    name: ClassVar[str] = "weight-vector"
    parameters: ClassVar[tuple[VariantParameter, ...]] = (
        VariantParameter("Gamma", True, 100.0, (1e-2, 1e6), "adaptation gains Γ_i of the weight vectors"),
    )
    replaces_norm_term: ClassVar[bool] = True

    def state_rows(self, n, rules):
        return n * rules

    def initial_state(self, n, rules, x0, params):
        P = params["Gamma"].shape[0]
        return torch.zeros(n * rules, P, dtype=torch.float64)

    def alpha_term(self, i, ch, state, params, fuzzy):
        N = fuzzy.rules
        phi = _phi_rows(fuzzy, ch.fuzzy_in)
        W = state[i * N:(i + 1) * N]
        acc = W[0] * phi[0]
        for rule in range(1, N):
            acc = acc + W[rule] * phi[rule]
        return -acc

    def rates(self, chans, state, params, sigma, chain, fuzzy):
        N = fuzzy.rules
        out = []
        for i, ch in enumerate(chans):
            phi = _phi_rows(fuzzy, ch.fuzzy_in)
            g = ch.xi * ch.xi * ch.xi / ch.K
            for rule in range(N):
                out.append(params[i] * (g * phi[rule] - sigma[i] * state[i * N + rule]))
        return out


@dataclass(frozen=True)
class DisturbanceObserver(ControllerVariant):
    """A disturbance observer of the lumped unknown term in every channel, instead of the norm bound.

        d̂_i = p_i + ℓ_i x_i,   ṗ_i = −ℓ_i (d̂_i + b_i),   α_i = α_i^P + θ̂_i ξ_i³ S_i/(2 a_i² K_i) − d̂_i + ẇ_i [i >= 2]

    with b_i = x_{i+1} (i < n) and m̂ v (i = n): d̂_i follows f_i + d_i (in channel n also the
    dead zone's u − m̂ v) with bandwidth ℓ_i (dd̂_i = ℓ_i (F_i − d̂_i) dt + ℓ_i h_iᵀ dω).
    """

    name: ClassVar[str] = "disturbance-observer"
    parameters: ClassVar[tuple[VariantParameter, ...]] = (
        VariantParameter("ell", True, 5.0, (1e-2, 1e3), "observer gains ℓ_i (bandwidth, 1/s)"),
    )
    replaces_norm_term: ClassVar[bool] = True

    def state_rows(self, n, rules):
        return n

    def initial_state(self, n, rules, x0, params):
        ell = params["ell"].to(torch.float64)  # (P, n)
        return (-ell * x0.to(torch.float64)[None, :]).t().contiguous()

    def alpha_term(self, i, ch, state, params, fuzzy):
        d_hat = state[i] + params[i] * ch.x
        return -d_hat + ch.wdot if i > 0 else -d_hat

    def rates(self, chans, state, params, sigma, chain, fuzzy):
        return [-params[i] * (state[i] + params[i] * ch.x + chain[i]) for i, ch in enumerate(chans)]


VARIANTS: dict[str, type[ControllerVariant]] = {
    cls.name: cls for cls in (IntegralAction, WeightVectorFuzzy, DisturbanceObserver)
}


def variant_from_dict(data) -> ControllerVariant | None:
    """A variant from {"variant": name, **settings} (or a bare name); None or "paper" for the paper's structure."""
    if data is None:
        return None
    if isinstance(data, str):
        data = {"variant": data}
    if not isinstance(data, dict) or "variant" not in data:
        raise ScenarioError(f"controller = {data!r}; give {{\"variant\": NAME, ...settings}} with NAME one of "
                            f"{', '.join(VARIANTS)} (or \"paper\")")
    name = data["variant"]
    if name == "paper":
        if len(data) > 1:
            raise ScenarioError(f"controller variant \"paper\" takes no settings; got {sorted(set(data) - {'variant'})}")
        return None
    if name not in VARIANTS:
        raise ScenarioError(f"controller variant = {name!r}; choose one of paper, {', '.join(VARIANTS)}")
    cls = VARIANTS[name]
    settings = {k: v for k, v in data.items() if k != "variant"}
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(settings) - set(known))
    if unknown:
        allowed = ", ".join(known) or "none"
        raise ScenarioError(f"controller variant {name!r}: unknown setting(s) {unknown}; allowed: {allowed}")
    try:
        return cls(**settings)
    except TypeError as exc:
        raise ScenarioError(f"controller variant {name!r}: {exc}") from exc
