"""Command filters: the second-order fast filter of eq. (13) and a first-order low-pass option.

Each filter i = 2..n takes the virtual control α_{i-1} and produces w_i with a derivative
estimate ẇ_i (SPEC §3.4, erratum E6: the filters are i = 2..n). State per filter: w_i and
a second variable ζ_{i,2} (unused by the first-order filter).

Shapes: every argument is a tensor broadcastable to (..., m) where m is the number of
filters handled at once (1 inside the channel loop, n-1 for the state update).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ._errors import ScenarioError

__all__ = ["CommandFilter", "LevantFilter", "ImplicitLevantFilter", "FirstOrderFilter", "signed_sqrt"]


def signed_sqrt(e: torch.Tensor) -> torch.Tensor:
    """|e|^(1/2) sign(e) with a finite derivative everywhere.

    The exact derivative is infinite at e = 0 (NaN under autograd, NUMERICS.md). |e| is floored
    at eps² of the dtype before the root: the value changes by at most eps (round-off) and the
    derivative is capped at 1/(2 eps).
    """
    floor = torch.finfo(e.dtype).eps ** 2
    return torch.sign(e) * torch.sqrt(torch.clamp(e.abs(), min=floor))


class CommandFilter:
    """Interface. ``zeta``, ``zeta_m`` are the design gains (shape broadcastable to (..., 1))."""

    def derivative(self, w: torch.Tensor, z2: torch.Tensor, alpha_prev: torch.Tensor,
                   zeta: torch.Tensor, zeta_m: torch.Tensor) -> torch.Tensor:
        """ẇ_i (the filter's derivative estimate ζ_{i,1}) at the current state."""
        raise NotImplementedError

    def update(self, w: torch.Tensor, z2: torch.Tensor, alpha_prev: torch.Tensor, wdot: torch.Tensor,
               zeta: torch.Tensor, zeta_m: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(w_{k+1}, ζ_{2,k+1}) from the state at step k."""
        raise NotImplementedError


@dataclass(frozen=True)
class LevantFilter(CommandFilter):
    """Eq. (13), explicit Euler: the reference scheme of SPEC §4 (default).

        ζ_{i,1} = -ζ |w_i - α_{i-1}|^(1/2) sign(w_i - α_{i-1}) + ζ_{i,2},   ẇ_i = ζ_{i,1}
        dζ_{i,2}/dt = -ζ_m sign(ζ_{i,2} - ζ_{i,1})
    """

    def derivative(self, w, z2, alpha_prev, zeta, zeta_m):
        return -zeta * signed_sqrt(w - alpha_prev) + z2

    def update(self, w, z2, alpha_prev, wdot, zeta, zeta_m, dt):
        return w + dt * wdot, z2 - dt * zeta_m * torch.sign(z2 - wdot)


@dataclass(frozen=True)
class ImplicitLevantFilter(CommandFilter):
    """Eq. (13) with the backward-Euler (implicit) step of the super-twisting differentiator.

    Closed form (Mojallizadeh, Brogliato & Acary, IJRNC 2021; NUMERICS.md): with
    a = h ζ and b = α - w - h ζ_2,
        |b| <= h² ζ_m:  w' = α,                   ζ_2' = ζ_2 + b/h
        otherwise:      q = (-a + sqrt(a² + 4(|b| - h² ζ_m)))/2,
                        w' = α - sign(b) q²,      ζ_2' = ζ_2 + sign(b) h ζ_m
    No singular derivative and less chattering. The derivative estimate fed to the laws is
    ζ_{i,2}: in the sliding phase backward Euler gives w_{k+1} = α_k and ζ_2' = (w_{k+1} - w_k)/h,
    the scheme's own derivative of w. (The explicit ζ_{i,1} = -ζ|w - α|^(1/2) sign + ζ_2 is biased
    here: w lags α by one step, so it adds ζ (h |α̇|)^(1/2), about 0.6 at ζ = 20, h = 1e-3.)
    """

    def derivative(self, w, z2, alpha_prev, zeta, zeta_m):
        return z2.expand(torch.broadcast_shapes(w.shape, z2.shape, alpha_prev.shape))

    def update(self, w, z2, alpha_prev, wdot, zeta, zeta_m, dt):
        h = dt
        a = h * zeta
        b = alpha_prev - w - h * z2
        thr = h * h * zeta_m
        inside = b.abs() <= thr
        # Sanitise the root's argument on the unselected branch (torch.where passes its NaN gradients).
        excess = torch.where(inside, torch.ones_like(b), b.abs() - thr)
        q = 0.5 * (-a + torch.sqrt(a * a + 4.0 * excess))
        sb = torch.sign(b)
        w_out = torch.where(inside, alpha_prev.expand_as(b), alpha_prev - sb * q * q)
        z_out = torch.where(inside, z2 + b / h, z2 + sb * h * zeta_m)
        return w_out, z_out


@dataclass(frozen=True)
class FirstOrderFilter(CommandFilter):
    """First-order low-pass filter τ ẇ_i = α_{i-1} - w_i (the DSC-style comparison, paper §V).

    Args:
        tau: time constant τ > 0 in seconds. ζ, ζ_m are ignored; ζ_{i,2} stays at its start value.
    """

    tau: float = 0.02

    def __post_init__(self) -> None:
        if not (self.tau > 0):
            raise ScenarioError(f"FirstOrderFilter.tau = {self.tau!r}; it must be > 0 seconds")

    def derivative(self, w, z2, alpha_prev, zeta, zeta_m):
        return (alpha_prev - w) / self.tau

    def update(self, w, z2, alpha_prev, wdot, zeta, zeta_m, dt):
        return w + dt * wdot, z2
