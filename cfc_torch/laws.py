"""The adaptive fuzzy command-filtered control laws, section III of the paper.

With z_i = x_i - w_i, ξ_i = z_i - r_i, K_i = kb_i⁴ - ξ_i⁴, B_i = s ξ_i k̇b_i / kb_i:

    α_1 = -c_1 z_1 - θ̂_1 ξ_1³ S_1/(2 a_1² K_1) + ẋ_d - (3/4) ξ_1 K_1^(-1/3) + B_1            (25)
    α_i = -c_i z_i - θ̂_i ξ_i³ S_i/(2 a_i² K_i) - (1/4) ξ_i K_i - (3/4) ξ_i K_i^(-1/3) + B_i    (39)
    v   = (1/m̂)[-c_n z_n - θ̂_n ξ_n³ S_n/(2 a_n² K_n) - (1/4) ξ_n K_n - (3/4) ξ_n K_n^(-1/3) + B_n]  (53)
    ṙ_i = (w_{i+1} - α_i + r_{i+1}) - c_i r_i  (i < n),   ṙ_n = -c_n r_n                      (26), (40), (54)
    dθ̂_i/dt = γ_i ξ_i⁶ S_i / (2 a_i² K_i²) - σ_i θ̂_i                                          (27), (41), (55)

Errata followed (SPEC §8): E2 (S multiplies), E3 (s = +1 by default, the derived sign;
s = -1 reproduces the printed sign), E4 (exponent -1/3), E5 (m̂ for the unknown slope,
ξ_n⁶ in (55)). The fuzzy input is X_1 = [x_1, x_d, ẋ_d, ξ_1], X_i = [x_i, w_i, ẇ_i, ξ_i],
so the channels are evaluated in order: ẇ_i needs α_{i-1}.
"""

from __future__ import annotations

from dataclasses import dataclass
from collections.abc import Sequence
from typing import NamedTuple

import torch

from ._errors import ScenarioError
from .filters import CommandFilter
from .fuzzy import FuzzyBasis
from .variants import ChannelTerms, ControllerVariant

__all__ = ["ControllerOptions", "LawsOutput", "LawRows", "control_laws", "law_rows"]


@dataclass(frozen=True, kw_only=True)
class ControllerOptions:
    """Choices the printed paper leaves open (SPEC §8).

    Attributes:
        kb_rate_sign: +1 (default, derived; erratum E3) or -1 (as printed in (25), (39), (53)).
        m_hat: design constant m̂ > 0 standing for the unknown dead-zone slope in (53) (E5).
        compensation: True (default) integrates the error compensation signals r_i of (26),
            (40), (54); False holds r_i ≡ 0 (ṙ_i = 0, so ξ_i = z_i): filtered backstepping
            without compensation, the comparison design of the paper's section V.A. The
            scenario's initial r must then be 0 (Scenario checks it).
        variant: None (default) for the paper's structure, or a controller variant of the same
            family (`cfc_torch.variants`: IntegralAction, WeightVectorFuzzy, DisturbanceObserver),
            an explicit departure from the paper whose parameters are fields of `Gains`.
    """

    kb_rate_sign: float = 1.0
    m_hat: float = 1.0
    compensation: bool = True
    variant: ControllerVariant | None = None

    def __post_init__(self) -> None:
        if self.variant is not None and not isinstance(self.variant, ControllerVariant):
            raise ScenarioError(
                f"ControllerOptions.variant = {self.variant!r}; give None (the paper's structure) or a controller "
                "variant, e.g. cfc_torch.IntegralAction()"
            )
        if self.kb_rate_sign not in (1.0, -1.0):
            raise ScenarioError(
                f"ControllerOptions.kb_rate_sign = {self.kb_rate_sign!r}; use +1 (derived, default) or -1 (printed paper)"
            )
        if not (self.m_hat > 0):
            raise ScenarioError(f"ControllerOptions.m_hat = {self.m_hat!r}; it must be > 0")
        if not isinstance(self.compensation, bool):
            raise ScenarioError(f"ControllerOptions.compensation = {self.compensation!r}; use True or False")


class LawsOutput(NamedTuple):
    """Everything the laws compute at one step. Channels first: B = batch shape (P, paths)."""

    xi: torch.Tensor  # (n, *B) ξ_i
    K: torch.Tensor  # (n, *B) kb⁴ - ξ⁴ (raw, may be <= 0)
    alpha: torch.Tensor  # (n, *B) α_1..α_{n-1}, and m̂ v in the last row
    v: torch.Tensor  # (*B,) the control before the dead zone
    wdot: torch.Tensor  # (n, *B) ẇ_1 = ẋ_d, ẇ_i = ζ_{i,1}
    r_dot: torch.Tensor  # (n, *B)
    theta_dot: torch.Tensor  # (n, *B)
    barrier_ok: torch.Tensor  # (*B,) bool, every K_i > 0


class LawRows(NamedTuple):
    """`LawsOutput` channel by channel: lists of n tensors, each broadcastable to the batch B."""

    xi: list[torch.Tensor]
    K: list[torch.Tensor]
    alpha: list[torch.Tensor]
    v: torch.Tensor
    wdot: list[torch.Tensor]
    r_dot: list[torch.Tensor]
    theta_dot: list[torch.Tensor]
    barrier_ok: torch.Tensor
    eta_dot: list[torch.Tensor]  # the variant's state derivatives (empty for the paper's structure)


def control_laws(
    x: torch.Tensor,
    w: torch.Tensor,
    z2: torch.Tensor,
    r: torch.Tensor,
    theta: torch.Tensor,
    xd: torch.Tensor,
    xd_dot: torch.Tensor,
    kb: torch.Tensor,
    kb_dot: torch.Tensor,
    gains: tuple[torch.Tensor, ...],
    command_filter: CommandFilter,
    fuzzy: FuzzyBasis,
    options: ControllerOptions,
) -> LawsOutput:
    """Evaluate (25)-(27), (39)-(41), (53)-(55) and the filter derivative (13) at one step.

    Channels come first so that the batch (paths) is the innermost, vectorised axis.

    Args:
        x: plant state, (n, *B).   w: filter outputs w_2..w_n, (n-1, *B).
        z2: filter states ζ_{i,2}, (n-1, *B).   r: compensation signals, (n, *B).
        theta: adaptive estimates θ̂, (n, *B).
        xd, xd_dot: reference and its rate, 0-dim (or broadcastable to B).
        kb, kb_dot: barrier bounds and rates, broadcastable to (n, *B) (e.g. shape (n, 1, 1)).
        gains: (c, a, gamma, sigma) broadcastable to (n, *B) (e.g. (n, P, 1)), then (zeta, zeta_m)
            broadcastable to B (e.g. (P, 1)).

    A path whose K_i <= 0 gets K_i := 1 in every formula (flagged by ``barrier_ok``), so
    its values stay finite and no NaN reaches other paths or the gradients (NUMERICS.md).
    """
    n = x.shape[0]

    def rows(t: torch.Tensor, m: int = n) -> list[torch.Tensor]:
        return list(t.expand(m, *t.shape[1:]).unbind(0)) if t.shape[0] == 1 else list(t.unbind(0))

    c, a, gamma, sigma, zeta, zeta_m = gains
    out = law_rows(rows(x), rows(w, n - 1), rows(z2, n - 1), rows(r), rows(theta), xd, xd_dot, rows(kb),
                   rows(kb_dot), (rows(c), rows(a), rows(gamma), rows(sigma), zeta, zeta_m),
                   command_filter, fuzzy, options)
    B = torch.broadcast_shapes(*(t.shape for t in out.xi))
    st = lambda ts: torch.stack([t.expand(B) for t in ts], dim=0)  # noqa: E731
    return LawsOutput(xi=st(out.xi), K=st(out.K), alpha=st(out.alpha), v=out.v, wdot=st(out.wdot),
                      r_dot=st(out.r_dot), theta_dot=st(out.theta_dot), barrier_ok=out.barrier_ok)


def law_rows(
    x: list[torch.Tensor],
    w: list[torch.Tensor],
    z2: list[torch.Tensor],
    r: list[torch.Tensor],
    theta: list[torch.Tensor],
    xd: torch.Tensor,
    xd_dot: torch.Tensor,
    kb: list[torch.Tensor],
    kb_dot: list[torch.Tensor],
    gains: tuple,
    command_filter: CommandFilter,
    fuzzy: FuzzyBasis,
    options: ControllerOptions,
    eta: Sequence[torch.Tensor] = (),
    variant_params: Sequence[torch.Tensor] = (),
) -> LawRows:
    """`control_laws` with every channel a separate tensor (what the step uses).

    x, r, theta, kb, kb_dot: n tensors each; w, z2: n-1 (filters 2..n); gains: (c, a, gamma,
    sigma) as n tensors each, then zeta, zeta_m. Every tensor broadcasts to the batch B.
    eta, variant_params: the rows of the controller variant's state and parameters
    (`options.variant`; empty for the paper's structure).
    Channel by channel and elementwise, with no stack and no reduction over a channel axis:
    under torch.compile the step then fuses into one loop over the paths (see `step`).
    """
    c, a, gamma, sigma, zeta, zeta_m = gains
    n = len(x)
    variant = options.variant
    eta, variant_params = list(eta), list(variant_params)
    drop_norm = variant is not None and variant.replaces_norm_term
    w_full = [xd, *w]  # w_1 = x_d (14)
    xi, K, alphas, wdots, r_dot, theta_dot = [], [], [], [], [], []
    chans: list[ChannelTerms] = []
    barrier_ok = None
    for i in range(n):
        z_i = x[i] - w_full[i]
        xi_i = z_i - r[i]
        xi2 = xi_i * xi_i
        # K = kb⁴ − ξ⁴ in factored form: near the barrier (|ξ| -> kb) the plain difference of two
        # fourth powers cancels its leading digits (one float32 ulp of kb_3⁴ ≈ 3,000 is ~2e-4),
        # while (kb − |ξ|) is computed exactly there (Sterbenz) and the other factors are benign.
        abs_xi = xi_i.abs()
        K_i = (kb[i] - abs_xi) * (kb[i] + abs_xi) * (kb[i] * kb[i] + xi2)
        pos = K_i > 0
        barrier_ok = pos if barrier_ok is None else barrier_ok & pos
        Ks_i = torch.where(pos, K_i, torch.ones_like(K_i))  # sanitised before any division or root
        inv_a2 = 1.0 / (a[i] * a[i])
        # K^(-1/3) as exp(-log(K)/3): its derivative is then -K^(-1/3)/(3K), from the saved value,
        # where pow's backward evaluates a second pow (pow was ~8 % of the fused VJP's time).
        cbrt_inv = torch.exp(torch.log(Ks_i) * (-1.0 / 3.0))
        common = -c[i] * z_i - 0.75 * xi_i * cbrt_inv + options.kb_rate_sign * xi_i * kb_dot[i] / kb[i]
        if i == 0:
            wdot_i = xd_dot
        else:
            wdot_i = command_filter.derivative(w[i - 1], z2[i - 1], alphas[i - 1], zeta, zeta_m)
        fuzzy_in = (x[i], w_full[i], wdot_i, xi_i)
        if drop_norm:  # the variant's approximator takes the norm term's place; θ̂_i is held
            alpha_i = common
            theta_dot.append(torch.zeros_like(theta[i]))
        else:
            S_i = fuzzy.S_cols(fuzzy_in)
            alpha_i = common - 0.5 * theta[i] * xi2 * xi_i / Ks_i * inv_a2 * S_i  # θ̂ ξ³ S / (2 a² K)
            # (27), (41), (55): adaptation with σ-modification.
            theta_dot.append(gamma[i] * (xi2 * xi2 * xi2) * S_i * 0.5 * inv_a2 / (Ks_i * Ks_i) - sigma[i] * theta[i])
        # ẋ_d in (25); the (1/4) ξ_i K_i term of (39), (53)
        alpha_i = alpha_i + wdot_i if i == 0 else alpha_i - 0.25 * xi_i * Ks_i
        if variant is not None:
            ch = ChannelTerms(x=x[i], z=z_i, xi=xi_i, K=Ks_i, kb=kb[i], wdot=wdot_i, fuzzy_in=fuzzy_in)
            chans.append(ch)
            extra = variant.alpha_term(i, ch, eta, variant_params, fuzzy)
            if extra is not None:
                alpha_i = alpha_i + extra
        xi.append(xi_i)
        K.append(K_i)
        alphas.append(alpha_i)
        wdots.append(wdot_i)
    v = alphas[n - 1] / options.m_hat
    # (26), (40), (54): compensation signals; the chain term uses w_{i+1} and r_{i+1} at step k.
    if not options.compensation:  # r_i ≡ 0: no compensation (the scenario starts r at 0)
        r_dot = [torch.zeros_like(ri) for ri in r]
    else:
        for i in range(n - 1):
            r_dot.append((w_full[i + 1] - alphas[i] + r[i + 1]) - c[i] * r[i])
        r_dot.append(-c[n - 1] * r[n - 1])
    eta_dot: list[torch.Tensor] = []
    if variant is not None:
        chain = [*x[1:], alphas[n - 1]]  # b_i: x_{i+1}, and m̂ v in the last channel
        eta_dot = variant.rates(chans, eta, variant_params, sigma, chain, fuzzy)
    return LawRows(xi=xi, K=K, alpha=alphas, v=v, wdot=wdots, r_dot=r_dot, theta_dot=theta_dot,
                   barrier_ok=barrier_ok, eta_dot=eta_dot)

