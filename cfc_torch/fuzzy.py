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
        object.__setattr__(self, "_rows", c.tolist())  # Python floats: constants of the step
        object.__setattr__(self, "_stacked", {})  # (d, dtype, device) -> the stacked form's constant tensors

    @property
    def rules(self) -> int:
        return self.centres.shape[0]

    def log_memberships(self, X: torch.Tensor, dim: int = -1) -> torch.Tensor:
        """L_l = Σ_j log μ_l(X_j) up to a term that is the same for every rule.

        Expanding -(X_j - c_lj)²/(2w²) = (c_lj X_j - c_lj²/2)/w² - X_j²/(2w²), the last term does
        not depend on l and cancels in φ and S; dropping it keeps the logits small (no 0/0,
        no overflow) and the cost at N·d multiply-adds. X: inputs along ``dim`` (size d);
        returns the rules along the same position (size N).
        """
        cols = X.movedim(dim, 0).unbind(0)
        return torch.stack(self.logit_rows(cols), dim=0).movedim(0, dim)

    def logit_rows(self, cols: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """The N logits L_l of `log_memberships`, from the d inputs given as separate tensors."""
        c, scale, offsets = self._logit_constants(len(cols))  # Python floats: no tensor op on them
        logits = []
        for row, off in zip(c, offsets, strict=True):
            acc = row[0] * cols[0]
            for j in range(1, len(cols)):
                acc = acc + row[j] * cols[j]
            logits.append(scale * acc - off)
        return logits

    def _logit_constants(self, d: int) -> tuple[list[list[float]], float, list[float]]:
        """The logits' constants for d inputs: the centres as N rows, 1/w² and the N offsets |c_l|²/(2w²)."""
        rows = self._centre_rows(d)
        scale = 1.0 / self.width**2
        return rows, scale, [0.5 * scale * sum(v * v for v in row) for row in rows]

    def _centre_rows(self, d: int) -> list[list[float]]:
        """The centres as N rows of d Python floats."""
        rows = self._rows
        if isinstance(rows[0], float):  # one centre list for every input
            return [[v] * d for v in rows]
        if len(rows[0]) != d:
            raise ScenarioError(f"FuzzyBasis has centres for {len(rows[0])} inputs, X has {d}")
        return rows

    def phi(self, X: torch.Tensor, dim: int = -1) -> torch.Tensor:
        """Normalised firing strengths φ(X), eq. (74). X: (..., d) -> (..., N) (along ``dim``)."""
        return torch.softmax(self.log_memberships(X, dim), dim=dim)

    def S(self, X: torch.Tensor, dim: int = -1) -> torch.Tensor:
        """S = Φ^T Φ = Σ_l φ_l² ∈ (0, 1]; X: inputs along ``dim`` -> that dim removed."""
        return self.S_cols(X.movedim(dim, 0).unbind(0))

    def phi_cols(self, cols: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """The N firing strengths φ_l(X) of eq. (74), rule by rule, from the d inputs as separate tensors.

        φ_l = e_l / Σ e_l' with e_l = exp(L_l - max L) (a softmax, elementwise as in `S_cols`).
        """
        L = self.logit_rows(cols)
        m = L[0]
        for Ll in L[1:]:
            m = torch.maximum(m, Ll)
        m = m.detach()
        e = [torch.exp(Ll - m) for Ll in L]
        tot = e[0]
        for el in e[1:]:
            tot = tot + el
        inv = 1.0 / tot
        return [el * inv for el in e]

    def S_cols(self, cols: Sequence[torch.Tensor]) -> torch.Tensor:
        """S from the d inputs given as separate, broadcastable tensors (shape: their broadcast).

        With e_l = exp(L_l - max L): S = Σ e_l² / (Σ e_l)², N exponentials and no division by
        zero (the largest e_l is 1). S is unchanged when every L_l moves by the same amount, so
        the shift is detached (its gradient is zero in exact arithmetic; detached, the backward
        skips it). Two forms of the same sums: under torch.compile rule by rule and elementwise,
        with no stacked rule axis and no reduction over it, so that the whole step fuses into one
        loop over the paths; eagerly with the rules stacked (one matrix product for the N·d
        multiply-adds), since there every tensor operation is a call of its own (paper example 1,
        8 paths, one thread: an eager forward 16 % faster and an eager gradient 30 % faster than
        rule by rule, equal to round-off).
        """
        if torch.compiler.is_compiling():
            return self._S_by_rule(cols)
        return self._S_stacked(cols)

    def _S_stacked(self, cols: Sequence[torch.Tensor]) -> torch.Tensor:
        """`S_cols` with the N logits as one (N, ...) tensor: L = C X / w² - |c_l|² / (2 w²)."""
        X = torch.stack(torch.broadcast_tensors(*cols))  # (d, ...)
        key = (len(cols), X.dtype, X.device)
        if key not in self._stacked:  # built once per input count, dtype and device, not every step
            rows, scale, offsets = self._logit_constants(len(cols))
            self._stacked[key] = (scale, torch.tensor(rows, dtype=X.dtype, device=X.device),  # (N, d)
                                  torch.tensor(offsets, dtype=X.dtype, device=X.device))  # (N,)
        scale, centres, offsets = self._stacked[key]
        L = scale * torch.tensordot(centres, X, dims=1) - offsets.reshape(-1, *[1] * (X.dim() - 1))  # (N, ...)
        e = torch.exp(L - L.amax(0).detach())
        tot = e.sum(0)
        return (e * e).sum(0) / (tot * tot)

    def _S_by_rule(self, cols: Sequence[torch.Tensor]) -> torch.Tensor:
        """`S_cols` rule by rule, elementwise (the form the compiled step fuses)."""
        L = self.logit_rows(cols)
        m = L[0]
        for Ll in L[1:]:
            m = torch.maximum(m, Ll)
        m = m.detach()
        tot = sq = None
        for Ll in L:
            el = torch.exp(Ll - m)
            tot = el if tot is None else tot + el
            sq = el * el if sq is None else sq + el * el
        return sq / (tot * tot)
