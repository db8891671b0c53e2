"""Unconstrained parameters θ <-> admissible gains (SPEC §3.3: c_i > 3/2; a_i, γ_i, σ_i, ζ > 0).

Every tuned gain g with floor f (f = c_min for c, 0 otherwise) and search box f + [lo, hi]
is the image of one unconstrained real θ:

    g = f + (lo + e^θ) / (1 + e^θ / hi),   i.e.  log(g - f) = logaddexp(θ, log lo) - softplus(θ - log hi)

For lo << g - f << hi this is g - f ≈ e^θ: the search is log-scaled, so a unit step in θ
multiplies the gain by e whatever its size, and gains spanning decades (γ from 1e-2 to 1e6)
are a few units of θ apart. Towards the ends the map saturates smoothly, so *every* real θ
(even ±1e6) gives a finite gain in [f + lo, f + hi] (open in exact arithmetic, closed in
floating point), so strictly above the floor: the theory's region is never left, float
overflow never happens, and the gradient never vanishes abruptly (no clamp).
The inverse is closed-form: θ = log(hi (d - lo) / (hi - d)) with d = g - f.

The same box is the random-search baseline's (tuning.random_search samples log-uniformly in it).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import torch

from cfc_torch import Gains
from cfc_torch.gains import default_zeta_m

__all__ = ["DEFAULT_BOX", "GAIN_NAMES", "GainSpace", "ParamError", "gentle_start", "parse_tune"]

GAIN_NAMES = ("c", "a", "gamma", "sigma", "zeta", "zeta_m")
_CHANNEL = ("c", "a", "gamma", "sigma")
DEFAULT_TUNE = ("c", "a", "gamma", "sigma", "zeta")

# Search box for g - floor, per gain: (lo, hi). Wide on purpose (decades); the theory only
# asks for the floors. ζ below 1 makes the command filter too slow to follow α at all.
DEFAULT_BOX: dict[str, tuple[float, float]] = {
    "c": (1e-2, 1e2),  # c in (c_min + 0.01, c_min + 100)
    "a": (1e-2, 1e2),
    "gamma": (1e-2, 1e6),
    "sigma": (1e-3, 1e2),
    "zeta": (1.0, 1e3),
    "zeta_m": (1e-1, 1e6),
}


class ParamError(ValueError):
    """Bad tuning parameterisation: unknown gain name, bad box, start outside the box."""


def parse_tune(spec: str | Iterable[str] | None) -> tuple[str, ...]:
    """'c,zeta' or ['c', 'zeta'] -> ('c', 'zeta'); None -> the default (c, a, gamma, sigma, zeta)."""
    if spec is None:
        return DEFAULT_TUNE
    names = [s.strip() for s in (spec.split(",") if isinstance(spec, str) else spec)]
    names = [s for s in names if s]
    if not names:
        raise ParamError(f"tune = {spec!r} names no gain; give a comma-separated subset of {', '.join(GAIN_NAMES)}")
    bad = [s for s in names if s not in GAIN_NAMES]
    if bad:
        raise ParamError(f"tune = {spec!r}: unknown gain(s) {bad}; choose from {', '.join(GAIN_NAMES)}")
    if len(set(names)) != len(names):
        raise ParamError(f"tune = {spec!r} names a gain twice")
    return tuple(n for n in GAIN_NAMES if n in names)  # canonical order


def _forward(theta: torch.Tensor, floor: float, lo: float, hi: float) -> torch.Tensor:
    log_d = torch.logaddexp(theta, torch.full_like(theta, math.log(lo))) - torch.nn.functional.softplus(
        theta - math.log(hi)
    )
    # The clamp only removes round-off (an ulp past lo or hi); the map's slope is ~0 there anyway.
    return floor + torch.clamp(torch.exp(log_d), lo, hi)


def _inverse(value: torch.Tensor, floor: float, lo: float, hi: float) -> torch.Tensor:
    d = value.to(torch.float64) - floor
    return torch.log(hi * (d - lo) / (hi - d))


@dataclass(frozen=True, kw_only=True, eq=False)
class GainSpace:
    """Which gains are tuned, their floors and boxes, and the fixed values of the others.

    Attributes:
        start: the start gains (no population dimension); fixed gains keep these values.
        n: number of channels (the scenario's n).
        tune: names of the tuned gains, a subset of c, a, gamma, sigma, zeta, zeta_m. Tuning
            zeta alone keeps ζ_m tied to ζ by SPEC §3.5 (if the start has no explicit ζ_m);
            naming zeta_m makes it a free gain of its own.
        c_min: floor of c (SPEC §3.3: the theory asks c_i > 3/2).
        box: per gain, (lo, hi) for g - floor; missing names use DEFAULT_BOX.

    θ is a flat float64 vector: for each tuned gain in GAIN_NAMES order, n entries
    (channel gains) or 1 (zeta, zeta_m). See :meth:`layout`.
    """

    start: Gains
    n: int
    tune: tuple[str, ...] = DEFAULT_TUNE
    c_min: float = 1.5
    box: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tune", parse_tune(self.tune))
        if self.start.population is not None:
            raise ParamError("GainSpace.start has a population dimension; give one candidate (Gains.select(i))")
        if not (isinstance(self.c_min, (int, float)) and math.isfinite(self.c_min) and self.c_min >= 0):
            raise ParamError(f"c_min = {self.c_min!r}; give a finite number >= 0 (the theory asks c_i > 3/2)")
        full = dict(DEFAULT_BOX)
        for name, lohi in dict(self.box).items():
            if name not in GAIN_NAMES:
                raise ParamError(f"box has unknown gain {name!r}; choose from {', '.join(GAIN_NAMES)}")
            try:
                lo, hi = (float(v) for v in lohi)
            except (TypeError, ValueError) as exc:
                raise ParamError(f"box.{name} = {lohi!r}; give [lo, hi], two numbers") from exc
            if not (0 < lo < hi < math.inf):
                raise ParamError(f"box.{name} = [{lo}, {hi}]; need 0 < lo < hi < inf (bounds on gain - floor)")
            full[name] = (lo, hi)
        object.__setattr__(self, "box", full)
        # The start of every tuned gain must lie strictly inside its box.
        for name in self.tune:
            val = self.start_value(name)
            lo, hi = self.bounds(name)
            with torch.no_grad():
                bad = (val <= lo) | (val >= hi)
            if bool(bad.any()):
                raise ParamError(
                    f"start {name} = {val.tolist()} is outside the search box ({lo:g}, {hi:g})"
                    + (f" (c must exceed c_min = {self.c_min:g}, SPEC §3.3)" if name == "c" else "")
                    + "; change the start gains, or widen the box (config [box] or GainSpace(box=...))"
                )

    # ------------------------------------------------------------------ layout
    def floor(self, name: str) -> float:
        return float(self.c_min) if name == "c" else 0.0

    def bounds(self, name: str) -> tuple[float, float]:
        """(lowest, highest) value of the gain itself (floor + box), both excluded."""
        lo, hi = self.box[name]
        return self.floor(name) + lo, self.floor(name) + hi

    def size(self, name: str) -> int:
        return self.n if name in _CHANNEL else 1

    def layout(self) -> list[tuple[str, slice]]:
        """[(gain name, slice into θ)] in θ order."""
        out, at = [], 0
        for name in self.tune:
            out.append((name, slice(at, at + self.size(name))))
            at += self.size(name)
        return out

    @property
    def dim(self) -> int:
        return sum(self.size(n) for n in self.tune)

    def labels(self) -> list[str]:
        """Names of θ's entries, e.g. ['c_1', 'c_2', 'c_3', 'zeta']."""
        return [f"{n}_{i + 1}" if n in _CHANNEL else n for n, s in self.layout() for i in range(s.stop - s.start)]

    def start_value(self, name: str) -> torch.Tensor:
        """The start value of one gain as a float64 tensor of shape (n,) or ()."""
        if name == "zeta_m":
            z = self.start.zeta_m
            return (default_zeta_m(self.start.zeta) if z is None else z).detach().to(torch.float64).reshape(())
        t = getattr(self.start, name).detach().to(torch.float64)
        return t.expand(self.n).clone() if name in _CHANNEL else t.reshape(())

    # ------------------------------------------------------------------ maps
    def to_theta(self, gains: Gains | None = None) -> torch.Tensor:
        """θ (dim,) float64 of given gains (default: the start). Raises ParamError outside the box."""
        space = self if gains is None else GainSpace(start=gains, n=self.n, tune=self.tune, c_min=self.c_min,
                                                     box=self.box)
        parts = []
        for name in self.tune:
            lo, hi = self.box[name]
            parts.append(_inverse(space.start_value(name), self.floor(name), lo, hi).reshape(-1))
        return torch.cat(parts) if parts else torch.zeros(0, dtype=torch.float64)

    def to_gains(self, theta: torch.Tensor) -> Gains:
        """Gains from θ of shape (dim,) or (P, dim) (a population); differentiable in θ.

        Fixed gains keep the start values (broadcast over the population).
        """
        if theta.dim() not in (1, 2) or theta.shape[-1] != self.dim:
            raise ParamError(f"theta has shape {tuple(theta.shape)}; expected ({self.dim},) or (P, {self.dim})")
        pop = theta.shape[0] if theta.dim() == 2 else None
        kw: dict[str, torch.Tensor | None] = {}
        for name, sl in self.layout():
            lo, hi = self.box[name]
            val = _forward(theta[..., sl], self.floor(name), lo, hi)
            kw[name] = val if name in _CHANNEL else val[..., 0]
        for name in GAIN_NAMES:
            if name in kw:
                continue
            if name == "zeta_m" and self.start.zeta_m is None:
                kw[name] = None  # tied to ζ by SPEC §3.5
                continue
            val = self.start_value(name)
            if pop is not None:
                val = val.expand(pop, *val.shape).clone()
            kw[name] = val
        return Gains(**kw)

    def sample(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """θ of `count` candidates, log-uniform in the box of every tuned gain: (count, dim).

        log(g - floor) is uniform on (log lo, log hi) (the open interval, so every draw maps back
        to a finite θ).
        """
        cols = []
        for name in self.tune:
            lo, hi = self.box[name]
            u = torch.rand(count, self.size(name), generator=generator, dtype=torch.float64)
            u = u.clamp(1e-6, 1 - 1e-6)
            d = torch.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))
            cols.append(_inverse(self.floor(name) + d, self.floor(name), lo, hi))
        return torch.cat(cols, dim=1) if cols else torch.zeros(count, 0, dtype=torch.float64)

    def describe(self, theta: torch.Tensor) -> dict[str, float]:
        """{label: gain value} for a θ (dim,), for logs."""
        g = self.to_gains(theta.detach())
        out = {}
        for name, sl in self.layout():
            val = getattr(g, name) if name != "zeta_m" else g.zeta_m
            vals = val.reshape(-1).tolist()
            for i, v in enumerate(vals):
                out[f"{name}_{i + 1}" if name in _CHANNEL else name] = float(v)
        return out


def gentle_start(gains: Gains, n: int, c_min: float = 1.5, offset: float = 0.1) -> Gains:
    """`gains` with every c_i set to c_min + offset: the least aggressive c the theory admits.

    On example 1 lowering c is what keeps the states inside their bounds (SPEC §7: c_i = 2 gave
    no violation in 300 paths where the paper's 5.7 violated on ~98%; measured here, c_i = 1.6
    gave none in 3,000), so this is a natural safe-side start for the tuner to climb from. It is
    a heuristic, not a guarantee: the tuner checks it like any other candidate.
    """
    if gains.population is not None:
        raise ParamError("gentle_start takes one candidate (no population dimension)")
    c = torch.full((n,), float(c_min) + float(offset), dtype=torch.float64)
    return Gains(c=c, a=gains.a, gamma=gains.gamma, sigma=gains.sigma, zeta=gains.zeta, zeta_m=gains.zeta_m)
