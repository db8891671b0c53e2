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
from typing import NamedTuple

import torch

from ._errors import ScenarioError
from .filters import CommandFilter
from .fuzzy import FuzzyBasis

__all__ = ["ControllerOptions", "LawsOutput", "control_laws"]


@dataclass(frozen=True, kw_only=True)
class ControllerOptions:
    """Choices the printed paper leaves open (SPEC §8).

    Attributes:
        kb_rate_sign: +1 (default, derived; erratum E3) or -1 (as printed in (25), (39), (53)).
        m_hat: design constant m̂ > 0 standing for the unknown dead-zone slope in (53) (E5).
    """

    kb_rate_sign: float = 1.0
    m_hat: float = 1.0

    def __post_init__(self) -> None:
        if self.kb_rate_sign not in (1.0, -1.0):
            raise ScenarioError(
                f"ControllerOptions.kb_rate_sign = {self.kb_rate_sign!r}; use +1 (derived, default) or -1 (printed paper)"
            )
        if not (self.m_hat > 0):
            raise ScenarioError(f"ControllerOptions.m_hat = {self.m_hat!r}; it must be > 0")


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
    c, a, gamma, sigma, zeta, zeta_m = gains
    n = x.shape[0]
    B = x.shape[1:]
    w_full = torch.cat([xd.expand(1, *B), w], dim=0)  # w_1 = x_d (14)
    z = x - w_full
    xi = z - r
    xi2 = xi * xi
    K = kb**4 - xi2 * xi2
    pos = K > 0
    barrier_ok = pos.all(dim=0)
    Ks = torch.where(pos, K, torch.ones_like(K))  # sanitised before any division or root
    inv_a2 = 1.0 / (a * a)
    fuzzy_coef = 0.5 * theta * xi2 * xi / Ks * inv_a2  # θ̂ ξ³ / (2 a² K), times S below
    # K^(-1/3) as exp(-log(K)/3): its derivative is then -K^(-1/3)/(3K), from the saved value,
    # where pow's backward evaluates a second pow (pow was ~8 % of the fused VJP's time).
    cbrt_inv = torch.exp(torch.log(Ks) * (-1.0 / 3.0))
    common = -c * z - 0.75 * xi * cbrt_inv + options.kb_rate_sign * xi * kb_dot / kb
    quartic = 0.25 * xi * Ks  # the (1/4) ξ_i K_i term of (39), (53) (not in (25))

    alphas, wdots, S_rows = [], [], []
    for i in range(n):
        if i == 0:
            wdot_i = xd_dot.expand(B)
        else:
            wdot_i = command_filter.derivative(w[i - 1], z2[i - 1], alphas[i - 1], zeta, zeta_m)
        S_i = fuzzy.S(torch.stack([x[i], w_full[i], wdot_i, xi[i]], dim=0), dim=0)
        alpha_i = common[i] - fuzzy_coef[i] * S_i
        alpha_i = alpha_i + (wdot_i if i == 0 else -quartic[i])  # ẋ_d in (25)
        alphas.append(alpha_i)
        wdots.append(wdot_i)
        S_rows.append(S_i)
    alpha = torch.stack(alphas, dim=0)
    wdot = torch.stack(wdots, dim=0)
    S = torch.stack(S_rows, dim=0)
    v = alpha[n - 1] / options.m_hat

    # (26), (40), (54): compensation signals; the chain term uses w_{i+1} and r_{i+1} at step k.
    r_dot_head = (w_full[1:] - alpha[:-1] + r[1:]) - c[:-1] * r[:-1]
    r_dot = torch.cat([r_dot_head, -c[-1:] * r[-1:]], dim=0)
    # (27), (41), (55): adaptation with σ-modification.
    theta_dot = gamma * (xi2 * xi2 * xi2) * S * 0.5 * inv_a2 / (Ks * Ks) - sigma * theta
    return LawsOutput(xi=xi, K=K, alpha=alpha, v=v, wdot=wdot, r_dot=r_dot, theta_dot=theta_dot,
                      barrier_ok=barrier_ok)
