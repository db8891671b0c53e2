"""Design gains of the controller (SPEC §3.3-3.5), with an optional population dimension.

`Gains` holds the per-channel tensors ``c, a, gamma, sigma`` of shape ``(n,)`` or
``(P, n)``, the filter gain ``zeta`` of shape ``()`` or ``(P,)`` and, optionally, the barrier
bounds ``kb`` of the design (`cfc_torch.BarrierBounds`; None: the scenario's). A leading ``P``
runs P gain candidates side by side on the same noise (common random numbers).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, fields
from typing import Any

import torch

from ._errors import GainsError
from .barrier import BarrierBounds
from .signals import Signal

__all__ = ["Gains", "default_zeta_m"]

_CHANNEL_FIELDS = ("c", "a", "gamma", "sigma")
#: The controller variants' parameters (cfc_torch.variants): per channel, or one per candidate.
_VARIANT_CHANNEL = ("Gamma", "ell")
_VARIANT_SCALAR = ("k_I",)
_NUMERIC = ("c", "a", "gamma", "sigma", "zeta", "zeta_m", "k_I", "Gamma", "ell")


def default_zeta_m(zeta: torch.Tensor) -> torch.Tensor:
    """ζ_m = 1.1 (ζ/1.5)² (SPEC §3.5, Levant's λ_1 = 1.5 L^½, λ_0 = 1.1 L)."""
    return 1.1 * (zeta / 1.5) ** 2


def _as_tensor(name: str, value: Any) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        t = value
    else:
        try:
            t = torch.as_tensor(value, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise GainsError(
                f"Gains.{name} = {value!r} is not numeric; pass a float, a list of floats or a tensor"
            ) from exc
    if not t.is_floating_point():
        t = t.to(torch.float64)
    return t


def _numeric_tree(value: Any) -> bool:
    """A number (not a bool), a tensor, or a non-empty list of such (nested): JSON-like gain input."""
    if isinstance(value, torch.Tensor):
        return True
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float)):
        return True
    return isinstance(value, (list, tuple)) and len(value) > 0 and all(_numeric_tree(v) for v in value)


@dataclass(frozen=True, kw_only=True)
class Gains:
    """Design gains, eqs. (25)-(27), (39)-(41), (53)-(55) and filter (13).

    Attributes:
        c: backstepping gains c_i (the tables' k_i, SPEC §8 E7), shape (n,) or (P, n).
        a: fuzzy-term gains a_i, shape (n,) or (P, n).
        gamma: adaptation rates γ_i, shape (n,) or (P, n).
        sigma: σ-modification leakages σ_i, shape (n,) or (P, n).
        zeta: filter gain ζ (the tables' h_i), shape () or (P,).
        zeta_m: filter gain ζ_m, shape () or (P,); ``None`` means 1.1 (ζ/1.5)².
        kb: the barrier bounds kb_i(t) of this design (SPEC §3, §9: design functions, not the
            plant's kc_i), replacing the scenario's; ``None`` keeps the scenario's. A population
            of bounds (offset (P, n)) goes with a population of gains.
        k_I: integral gain of `cfc_torch.IntegralAction`, shape () or (P,); None without it.
        Gamma: weight-vector adaptation gains Γ_i of `cfc_torch.WeightVectorFuzzy`, shape (n,)
            or (P, n); None without it.
        ell: observer gains ℓ_i of `cfc_torch.DisturbanceObserver`, shape (n,) or (P, n); None
            without it.
        The last three belong to a controller variant (`ControllerOptions.variant`): simulate
        refuses gains that lack the parameters of the scenario's variant, or carry another's.

    Scalars given for a per-channel field are broadcast to every channel by
    :meth:`broadcast`; validation (finite, > 0) happens at construction.
    """

    c: torch.Tensor
    a: torch.Tensor
    gamma: torch.Tensor
    sigma: torch.Tensor
    zeta: torch.Tensor
    zeta_m: torch.Tensor | None = None
    kb: BarrierBounds | None = None
    k_I: torch.Tensor | None = None
    Gamma: torch.Tensor | None = None
    ell: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.kb is not None and not isinstance(self.kb, BarrierBounds):
            raise GainsError(f"Gains.kb is a {type(self.kb).__name__}; give cfc_torch.BarrierBounds (or None for the "
                             "scenario's bounds), e.g. BarrierBounds.from_signal(cfc_torch.sines(...))")
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None or f.name == "kb":
                continue
            t = _as_tensor(f.name, value)
            object.__setattr__(self, f.name, t)
            with torch.no_grad():
                if not bool(torch.isfinite(t).all()):
                    raise GainsError(
                        f"Gains.{f.name} = {t.tolist()} has non-finite entries; every gain must be a finite number"
                    )
                if not bool((t > 0).all()):
                    raise GainsError(
                        f"Gains.{f.name} = {t.tolist()} has entries <= 0; the laws need every gain > 0 "
                        "(the theory, eqs. 65-66, asks c_i > 3/2 and a_i, γ_i, σ_i, ζ > 0)"
                    )
        for name in _CHANNEL_FIELDS + _VARIANT_CHANNEL:
            t = getattr(self, name)
            if t is not None and t.dim() > 2:
                raise GainsError(f"Gains.{name} has shape {tuple(t.shape)}; expected (n,) or (P, n)")
        for name in ("zeta", "zeta_m") + _VARIANT_SCALAR:
            t = getattr(self, name)
            if t is not None and t.dim() > 1:
                raise GainsError(f"Gains.{name} has shape {tuple(t.shape)}; expected () or (P,)")

    # ------------------------------------------------------------------ shapes
    @property
    def population(self) -> int | None:
        """P if any field carries a population dimension, else None."""
        sizes = {getattr(self, n).shape[0] for n in _CHANNEL_FIELDS + _VARIANT_CHANNEL
                 if getattr(self, n) is not None and getattr(self, n).dim() == 2}
        sizes |= {t.shape[0] for t in (self.zeta, self.zeta_m, self.k_I) if t is not None and t.dim() == 1}
        if self.kb is not None and self.kb.population is not None:
            sizes.add(self.kb.population)
        if len(sizes) > 1:
            raise GainsError(f"Gains fields disagree on the population size P: {sorted(sizes)}; use one P for all")
        return sizes.pop() if sizes else None

    def broadcast(self, n: int, *, dtype: torch.dtype, device: torch.device | str) -> tuple[torch.Tensor, ...]:
        """Return (c, a, gamma, sigma, zeta, zeta_m) as tensors of shape (P', n) and (P', 1).

        P' is the population size or 1. Differentiable: the tensors keep their autograd graph.
        """
        p = self.population or 1
        out = []
        for name in _CHANNEL_FIELDS:
            t = getattr(self, name).to(dtype=dtype, device=device)
            if t.dim() == 2 or t.numel() > 1:
                if t.shape[-1] != n:
                    raise GainsError(
                        f"Gains.{name} has {t.shape[-1]} channels, but the scenario has n = {n}; "
                        f"give {n} values or a scalar"
                    )
            out.append(t.reshape(-1, t.shape[-1] if t.dim() else 1).expand(p, n))
        zeta = self.zeta.to(dtype=dtype, device=device)
        zeta_m = default_zeta_m(zeta) if self.zeta_m is None else self.zeta_m.to(dtype=dtype, device=device)
        out.append(zeta.reshape(-1, 1).expand(p, 1))
        out.append(zeta_m.reshape(-1, 1).expand(p, 1))
        return tuple(out)

    def variant_fields(self) -> tuple[str, ...]:
        """The controller-variant parameters these gains carry (k_I, Gamma, ell that are not None)."""
        return tuple(name for name in _VARIANT_SCALAR + _VARIANT_CHANNEL if getattr(self, name) is not None)

    def broadcast_variant(self, layout: list[tuple[str, int]], n: int, *, dtype: torch.dtype,
                          device: torch.device | str) -> torch.Tensor:
        """The variant parameters named in ``layout`` [(field, rows)] as one (rows, P') tensor.

        A per-channel field gives n rows (a scalar is broadcast to every channel), a scalar
        field one. Differentiable. Raises GainsError for a missing field.
        """
        p = self.population or 1
        rows = []
        for name, count in layout:
            t = getattr(self, name)
            if t is None:
                raise GainsError(f"Gains.{name} is None, but the scenario's controller variant needs it; pass "
                                 f"Gains(..., {name}=...) (see cfc_torch.variants for its meaning and a start value)")
            t = t.to(dtype=dtype, device=device)
            if count == 1:
                rows.append(t.reshape(-1, 1).expand(p, 1))
                continue
            if (t.dim() == 2 or t.numel() > 1) and t.shape[-1] != n:
                raise GainsError(f"Gains.{name} has {t.shape[-1]} channels, but the scenario has n = {n}; give {n} "
                                 "values or a scalar")
            rows.append(t.reshape(-1, t.shape[-1] if t.dim() else 1).expand(p, n))
        if not rows:
            return torch.zeros(0, p, dtype=dtype, device=device)
        return torch.cat(rows, dim=1).t()

    def select(self, index: int) -> Gains:
        """The index-th candidate of a population, as Gains without a population dimension."""
        if self.population is None:
            raise GainsError("Gains.select needs a population dimension; these gains have none")
        kw = {}
        for f in fields(self):
            t = getattr(self, f.name)
            if f.name == "kb":
                kw["kb"] = t.select(index) if t is not None and t.population is not None else t
            elif t is None:
                kw[f.name] = None
            elif ((f.name in _CHANNEL_FIELDS + _VARIANT_CHANNEL and t.dim() == 2)
                  or (f.name in ("zeta", "zeta_m") + _VARIANT_SCALAR and t.dim() == 1)):
                kw[f.name] = t[index]
            else:
                kw[f.name] = t
        return Gains(**kw)

    @staticmethod
    def stack(candidates: list[Gains], kb_default: Signal | None = None) -> Gains:
        """Stack candidates without population dimension into one population (P = len).

        Where some candidates carry their own barrier bounds and others do not, the others get
        ``kb_default`` (the scenario's kb, a sum of sines); without it that is an error.
        """
        if not candidates:
            raise GainsError("Gains.stack needs at least one candidate")
        n = max(g.c.numel() for g in candidates)
        kw: dict[str, Any] = {}
        for name in _CHANNEL_FIELDS:
            kw[name] = torch.stack([getattr(g, name).to(torch.float64).expand(n) for g in candidates])
        kw["zeta"] = torch.stack([g.zeta.to(torch.float64).reshape(()) for g in candidates])
        if all(g.zeta_m is None for g in candidates):
            kw["zeta_m"] = None
        else:
            kw["zeta_m"] = torch.stack(
                [
                    (default_zeta_m(g.zeta) if g.zeta_m is None else g.zeta_m).to(torch.float64).reshape(())
                    for g in candidates
                ]
            )
        for name in _VARIANT_SCALAR + _VARIANT_CHANNEL:
            have = [getattr(g, name) is not None for g in candidates]
            if any(have) and not all(have):
                raise GainsError(f"Gains.stack: some candidates carry {name} and others do not; candidates of one "
                                 "population share one controller variant")
            if all(have):
                shape = (n,) if name in _VARIANT_CHANNEL else ()
                kw[name] = torch.stack([getattr(g, name).to(torch.float64).expand(shape) for g in candidates])
        own = [g.kb is not None for g in candidates]
        if all(own):
            kw["kb"] = BarrierBounds.stack([g.kb for g in candidates])
        elif any(own):
            if kb_default is None:
                raise GainsError("Gains.stack: some candidates carry barrier bounds kb and others do not; pass "
                                 "kb_default=scenario.kb for the others")
            base = BarrierBounds.from_signal(kb_default)
            kw["kb"] = BarrierBounds.stack([base if g.kb is None else g.kb for g in candidates])
        return Gains(**kw)

    def with_kb(self, kb: BarrierBounds | Signal | None) -> Gains:
        """These gains with other barrier bounds (a BarrierBounds, a sum of sines, or None)."""
        if kb is not None and not isinstance(kb, BarrierBounds):
            kb = BarrierBounds.from_signal(kb)
        return dataclasses.replace(self, kb=kb)

    # ------------------------------------------------------------------ I/O
    def to_dict(self) -> dict[str, Any]:
        """Plain-Python dict with keys c, a, gamma, sigma, zeta, zeta_m (zeta_m may be None), kb
        when the design has its own barrier bounds (a table in the form of TOML's [scenario.kb]),
        and the controller variant's parameters (k_I, Gamma, ell) that are set."""
        out = {
            f.name: (None if getattr(self, f.name) is None else getattr(self, f.name).detach().cpu().tolist())
            for f in fields(self) if f.name not in ("kb",) + _VARIANT_SCALAR + _VARIANT_CHANNEL
        }
        for name in self.variant_fields():
            out[name] = getattr(self, name).detach().cpu().tolist()
        if self.kb is not None:
            out["kb"] = self.kb.to_dict()
        return out

    def to_json(self, **kwargs: Any) -> str:
        return json.dumps(self.to_dict(), **kwargs)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Gains:
        missing = [k for k in ("c", "a", "gamma", "sigma", "zeta") if k not in data]
        if missing:
            raise GainsError(f"gains dict lacks keys {missing}; it needs c, a, gamma, sigma, zeta (zeta_m optional)")
        unknown = sorted(set(data) - {f.name for f in fields(cls)} - {"controller"})
        if unknown:
            raise GainsError(f"gains dict has unknown keys {unknown}; allowed: c, a, gamma, sigma, zeta, zeta_m, kb, "
                             "k_I, Gamma, ell, controller")
        for key in _NUMERIC:
            value = data.get(key)
            optional = key in ("zeta_m",) + _VARIANT_SCALAR + _VARIANT_CHANNEL
            if not (_numeric_tree(value) or (optional and value is None)):
                raise GainsError(f"gains {key} = {value!r}; give a number or a non-empty list of numbers (a list of "
                                 "lists for a population)" + (", or null (tied to zeta)" if key == "zeta_m" else ""))
        kb = data.get("kb")
        gains = cls(**{k: data.get(k) for k in _NUMERIC})
        if kb is None:
            return gains
        n = gains.c.shape[-1] if gains.c.dim() else None
        return gains.with_kb(BarrierBounds.from_dict(kb, n=n))

    @classmethod
    def from_json(cls, text: str) -> Gains:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise GainsError(f"gains JSON does not parse: {exc}") from exc
        if isinstance(data, dict) and "gains" in data and isinstance(data["gains"], dict):
            data = data["gains"]  # a cfc-tune output file
        if not isinstance(data, dict):
            raise GainsError(f"gains JSON must be an object, got {type(data).__name__}")
        return cls.from_dict(data)

    @classmethod
    def uniform(cls, n: int, *, c: float, a: float, gamma: float, sigma: float, zeta: float,
                zeta_m: float | None = None) -> Gains:
        """The same c, a, γ, σ on every one of n channels."""
        for name, val in (("c", c), ("a", a), ("gamma", gamma), ("sigma", sigma)):
            if not math.isfinite(float(val)):
                raise GainsError(f"Gains.{name} = {val!r} is not finite")
        return cls(c=[c] * n, a=[a] * n, gamma=[gamma] * n, sigma=[sigma] * n, zeta=zeta, zeta_m=zeta_m)
