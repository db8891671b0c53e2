"""Fuzzy basis functions of Lemma 3, eqs. (73)-(74).

    μ_l(s) = exp(-(s - c_l)² / (2 w²)),   φ_l(X) = Π_j μ_l(X_j) / Σ_l' Π_j μ_l'(X_j)
    S(X)   = Φ^T Φ = Σ_l φ_l(X)²  ∈ (0, 1]

φ is computed as a softmax of the log-memberships: the plain quotient is 0/0 once
|X| ≳ 40 (SPEC §3.2). S is exp(logsumexp(2L) - 2 logsumexp(L)), exact and stable.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ._errors import ScenarioError

__all__ = ["FuzzyBasis"]


@dataclass(frozen=True, eq=False)
class FuzzyBasis:
    """N Gaussian rules over d inputs.

    Args:
        centres: shape (N,) (the same centres for every input) or (N, d). Default: -3..3 (N = 7).
        width: the Gaussian width w > 0 (default 1, i.e. exp(-(s - c)²/2)).
    """

    centres: torch.Tensor | Sequence[float] = (-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0)
    width: float = 1.0

    def __post_init__(self) -> None:
        c = torch.as_tensor(self.centres, dtype=torch.float64)
        if c.dim() not in (1, 2) or c.shape[0] < 1 or not bool(torch.isfinite(c).all()):
            raise ScenarioError(f"FuzzyBasis.centres = {c.tolist()}; give N finite centres, shape (N,) or (N, d)")
        if not (self.width > 0):
            raise ScenarioError(f"FuzzyBasis.width = {self.width!r}; it must be > 0")
        object.__setattr__(self, "centres", c)

    @property
    def rules(self) -> int:
        return self.centres.shape[0]

    def log_memberships(self, X: torch.Tensor) -> torch.Tensor:
        """L_l = Σ_j log μ_l(X_j). X: (..., d) -> (..., N)."""
        c = self.centres.to(dtype=X.dtype, device=X.device)
        if c.dim() == 1:
            c = c[:, None]  # (N, 1): same centres for every input
        diff = X[..., None, :] - c  # (..., N, d)
        return -(diff * diff).sum(-1) / (2.0 * self.width**2)

    def phi(self, X: torch.Tensor) -> torch.Tensor:
        """Normalised firing strengths φ(X), eq. (74). X: (..., d) -> (..., N)."""
        return torch.softmax(self.log_memberships(X), dim=-1)

    def S(self, X: torch.Tensor) -> torch.Tensor:
        """S = Φ^T Φ = Σ_l φ_l², in (0, 1]. X: (..., d) -> (...)."""
        L = self.log_memberships(X)
        return torch.exp(torch.logsumexp(2.0 * L, dim=-1) - 2.0 * torch.logsumexp(L, dim=-1))
