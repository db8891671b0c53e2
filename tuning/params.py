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

The barrier bounds (tune name ``kb``) enter as one log-scale s_i per channel on the offset and
the amplitude of kb_i(t) together (`cfc_torch.BarrierBounds.scaled`): kb_i(t) = s_i · kb_i^0(t),
where kb^0 are the start's bounds (`GainSpace.kb_base`). A positive scale keeps every bound
> 0 over the horizon (its zeros and sign are kb^0's) and leaves B_i = ξ_i k̇b_i/kb_i unchanged;
s_i lives in the box (lo, hi) like any gain (floor 0), and hi is capped per channel by
`GainSpace.kb_limit`: the largest kb_i(t) the sampled loop tolerates (`barrier_limits`, SPEC §9).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import torch

from cfc_torch import BarrierBounds, Gains, Scenario, SumOfSines, sampled_loop_limit
from cfc_torch.gains import default_zeta_m
from cfc_torch.variants import VARIANTS

__all__ = ["DEFAULT_BOX", "GAIN_NAMES", "VARIANT_NAMES", "KB_EDGE_FRACTION", "GainSpace", "ParamError", "barrier_base", "barrier_limits", "parse_box",
           "gentle_start", "parse_tune"]

GAIN_NAMES = ("c", "a", "gamma", "sigma", "zeta", "zeta_m", "kb", "k_I", "Gamma", "ell")
_CHANNEL = ("c", "a", "gamma", "sigma", "kb", "Gamma", "ell")
#: The controller variants' parameters (cfc_torch.variants): None in gains of the paper's structure.
VARIANT_NAMES = ("k_I", "Gamma", "ell")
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
    "kb": (0.25, 4.0),  # scale of the start's barrier bounds; hi is also capped by GainSpace.kb_limit
    # the variants' parameters: their own default boxes (cfc_torch.variants)
    **{p.name: p.box for cls in VARIANTS.values() for p in cls.parameters},
}

#: Default fraction of the explicit-Euler edge dt·kb⁴/4 = 2 that the tuned kb may reach (SPEC §9).
KB_EDGE_FRACTION = 0.75


def barrier_base(scenario: Scenario, gains: Gains) -> BarrierBounds | None:
    """A design's barrier bounds kb_i(t): the gains' own, else the scenario's when they are sines
    (None otherwise: there is nothing to scale, and kb is not a design parameter)."""
    if gains.kb is not None:
        return gains.kb
    if isinstance(scenario.kb, SumOfSines):
        return BarrierBounds.from_signal(scenario.kb)
    return None


def barrier_limits(n: int, dt: float, fraction: float = KB_EDGE_FRACTION) -> tuple[float, ...]:
    """The largest kb_i(t) per channel that the tuner admits: (inf, L, ..., L).

    L = cfc_torch.sampled_loop_limit(dt, fraction): channels 2..n carry the term −(1/4) ξ_i K_i
    of (39), (53), a linear gain ≈ kb_i⁴/4 that explicit Euler with the control held over dt
    keeps stable only while dt·kb_i⁴/4 < 2; the default fraction keeps it <= 1.5 (at dt = 1e-3:
    kb_i <= 8.80). Channel 1's law (25) has no such term.
    """
    if not (isinstance(fraction, (int, float)) and 0 < fraction <= 1):
        raise ParamError(f"kb_edge = {fraction!r}; give the fraction of the sampled-loop edge dt·kb⁴/4 = 2 that kb may "
                         f"reach, in (0, 1] (default {KB_EDGE_FRACTION})")
    lim = sampled_loop_limit(dt, fraction)
    return (math.inf,) + (lim,) * (n - 1)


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


def _forward(theta: torch.Tensor, floor: float, lo: float, hi: float | torch.Tensor) -> torch.Tensor:
    """floor + (lo + e^θ)/(1 + e^θ/hi); hi may be a tensor broadcasting against θ (one per entry)."""
    hi_t = torch.as_tensor(hi, dtype=theta.dtype, device=theta.device)
    log_d = torch.logaddexp(theta, torch.full_like(theta, math.log(lo))) - torch.nn.functional.softplus(
        theta - torch.log(hi_t)
    )
    # The clamp only removes round-off (an ulp past lo or hi); the map's slope is ~0 there anyway.
    return floor + torch.minimum(torch.clamp(torch.exp(log_d), min=lo), hi_t)


def _inverse(value: torch.Tensor, floor: float, lo: float, hi: float | torch.Tensor) -> torch.Tensor:
    d = value.to(torch.float64) - floor
    hi_t = torch.as_tensor(hi, dtype=torch.float64)
    return torch.log(hi_t * (d - lo) / (hi_t - d))


def parse_box(values: Sequence[str], flag: str = "--box") -> dict[str, tuple[float, float]]:
    """Box overrides given as NAME=LO,HI strings (repeatable flag) as {name: (lo, hi)}.

    Raises ParamError naming the flag, the value and the form on bad input."""
    box = {}
    for v in values:
        name, _, rest = v.partition("=")
        try:
            lo, hi = (float(x) for x in rest.split(","))
        except ValueError:
            lo = hi = math.nan
        if name not in GAIN_NAMES:
            raise ParamError(f"{flag} {v}: unknown gain {name!r}; choose from {', '.join(GAIN_NAMES)}, e.g. {flag} kb=0.1,4")
        if not (0 < lo < hi < math.inf):
            raise ParamError(f"{flag} {v}: give NAME=LO,HI with 0 < LO < HI (bounds on gain - floor), e.g. {flag} kb=0.1,4")
        box[name] = (lo, hi)
    return box


@dataclass(frozen=True, kw_only=True, eq=False)
class GainSpace:
    """Which gains are tuned, their floors and boxes, and the fixed values of the others.

    Attributes:
        start: the start gains (no population dimension); fixed gains keep these values.
        n: number of channels (the scenario's n).
        tune: names of the tuned gains, a subset of c, a, gamma, sigma, zeta, zeta_m, kb and the
            controller variant's parameters (k_I, Gamma, ell; the start must carry them). Tuning
            zeta alone keeps ζ_m tied to ζ by SPEC §3.5 (if the start has no explicit ζ_m);
            naming zeta_m makes it a free gain of its own.
        c_min: floor of c (SPEC §3.3: the theory asks c_i > 3/2).
        box: per gain, (lo, hi) for g - floor; missing names use DEFAULT_BOX. For kb, the box
            bounds the scale s_i of the start's bounds (module docstring).
        kb_base: the barrier bounds at scale 1: the start's own (start.kb), else these (the
            scenario's kb as a table, `BarrierBounds.from_signal(scenario.kb)`); needed when kb
            is tuned.
        kb_limit: the largest kb_i(t) admitted per channel (n values, inf for none), e.g.
            `barrier_limits(n, dt)`; the scale's upper end is min(hi, kb_limit_i / max_t kb^0_i).
        kb_horizon: the horizon over which max_t kb^0_i(t) is taken (seconds; default 30).

    θ is a flat float64 vector: for each tuned gain in GAIN_NAMES order, n entries
    (channel gains, kb) or 1 (zeta, zeta_m). See :meth:`layout`.
    """

    start: Gains
    n: int
    tune: tuple[str, ...] = DEFAULT_TUNE
    c_min: float = 1.5
    box: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    kb_base: BarrierBounds | None = None
    kb_limit: tuple[float, ...] | None = None
    kb_horizon: float = 30.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "tune", parse_tune(self.tune))
        if self.start.population is not None:
            raise ParamError("GainSpace.start has a population dimension; give one candidate (Gains.select(i))")
        if self.start.kb is not None:
            object.__setattr__(self, "kb_base", self.start.kb)
        if "kb" in self.tune and self.kb_base is None:
            raise ParamError("tune names kb, but there are no barrier bounds to scale: give the start gains a kb table, "
                             "or GainSpace(kb_base=BarrierBounds.from_signal(scenario.kb))")
        if self.kb_base is not None and self.kb_base.n != self.n:
            raise ParamError(f"kb_base has {self.kb_base.n} channels; the scenario has n = {self.n}")
        if self.kb_limit is not None:
            lim = tuple(float(v) for v in self.kb_limit)
            if len(lim) != self.n or not all(v > 0 for v in lim):
                raise ParamError(f"kb_limit = {self.kb_limit!r}; give {self.n} values > 0 (inf for no limit)")
            object.__setattr__(self, "kb_limit", lim)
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
            lo, hi = self.limits(name)
            with torch.no_grad():
                bad = (val <= lo) | (val >= hi)
            if bool(bad.any()):
                if name == "kb":
                    raise ParamError(
                        f"the start's barrier bounds kb (scale 1) lie outside the kb box: scales ({float(lo[0]):g}, "
                        f"{[round(v, 4) for v in hi.tolist()]}) per channel; kb_limit {list(self.kb_limit or ())} "
                        "keeps dt·kb_i⁴/4 inside the sampled loop's stable range (SPEC §9). Lower the start's kb, or "
                        "raise kb_edge / the kb box"
                    )
                raise ParamError(
                    f"start {name} = {val.tolist()} is outside the search box ({float(lo.min()):g}, {float(hi.max()):g})"
                    + (f" (c must exceed c_min = {self.c_min:g}, SPEC §3.3)" if name == "c" else "")
                    + "; change the start gains, or widen the box (config [box] or GainSpace(box=...))"
                )

    # ------------------------------------------------------------------ layout
    def floor(self, name: str) -> float:
        return float(self.c_min) if name == "c" else 0.0

    def bounds(self, name: str) -> tuple[float, float]:
        """(lowest, highest) value of the gain itself (floor + box), both excluded.

        For kb: the box of the scale, before the per-channel cap of `limits`.
        """
        lo, hi = self.box[name]
        return self.floor(name) + lo, self.floor(name) + hi

    def _hi(self, name: str) -> torch.Tensor:
        """Upper end of g - floor per entry, shape (size,): the box's hi, for kb capped by kb_limit."""
        hi = torch.full((self.size(name),), float(self.box[name][1]), dtype=torch.float64)
        if name == "kb" and self.kb_limit is not None:
            peak = self.kb_base.maximum(self.kb_horizon).reshape(-1)
            hi = torch.minimum(hi, torch.tensor(self.kb_limit, dtype=torch.float64) / peak)
        return hi

    def limits(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(lowest, highest) value of each entry of the gain, shape (size,) each, both excluded."""
        lo = torch.full((self.size(name),), self.floor(name) + float(self.box[name][0]), dtype=torch.float64)
        return lo, self.floor(name) + self._hi(name)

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

    def start_value(self, name: str, gains: Gains | None = None) -> torch.Tensor:
        """The value of one gain of the start (or of `gains`) as float64, shape (n,) or ().

        For kb: the scale of the gains' bounds against kb_base (1 for the start, and for gains
        without bounds of their own, which use the scenario's).
        """
        g = self.start if gains is None else gains
        if name == "kb":
            return self._kb_scale(g)
        if name == "zeta_m":
            z = g.zeta_m
            return (default_zeta_m(g.zeta) if z is None else z).detach().to(torch.float64).reshape(())
        if name in VARIANT_NAMES and getattr(g, name) is None:
            raise ParamError(f"tune names {name}, but the gains have no {name}: it is a parameter of a controller "
                             "variant; select the variant ([scenario.options] variant, Scenario.with_controller) and "
                             "start from gains that carry it (ControllerVariant.with_defaults)")
        t = getattr(g, name).detach().to(torch.float64)
        return t.expand(self.n).clone() if name in _CHANNEL else t.reshape(())

    def _kb_scale(self, g: Gains) -> torch.Tensor:
        ones = torch.ones(self.n, dtype=torch.float64)
        if g.kb is None or g.kb is self.kb_base:
            return ones
        base = self.kb_base
        s = g.kb.offset.detach().to(torch.float64) / base.offset.to(torch.float64)
        same = (g.kb.terms == base.terms and bool(torch.equal(g.kb.omega, base.omega))
                and bool(torch.equal(g.kb.phase, base.phase))
                and bool(torch.allclose(g.kb.amplitude.detach().to(torch.float64),
                                        s[:, None] * base.amplitude.to(torch.float64), rtol=1e-9, atol=1e-12)))
        if not same:
            raise ParamError("these gains' barrier bounds kb are not a per-channel scaling of the kb the space tunes "
                             "(kb_base); start the tuner from them instead (--start FILE)")
        return s

    def _kb(self, scale: torch.Tensor) -> BarrierBounds:
        """kb_base scaled per channel; scale (n,) or (P, n), differentiable."""
        base = self.kb_base
        off = scale * base.offset.to(scale.dtype)
        amp = scale.unsqueeze(-1) * base.amplitude.to(scale.dtype)
        return BarrierBounds(offset=off, amplitude=amp, omega=base.omega, phase=base.phase)

    # ------------------------------------------------------------------ maps
    def to_theta(self, gains: Gains | None = None) -> torch.Tensor:
        """θ (dim,) float64 of given gains (default: the start). Raises ParamError outside the box."""
        parts = []
        for name in self.tune:
            lo = self.box[name][0]
            val = self.start_value(name, gains)
            lo_v, hi_v = self.limits(name)
            if bool(((val.reshape(-1) <= lo_v) | (val.reshape(-1) >= hi_v)).any()):
                raise ParamError(f"{name} = {val.tolist()} lies outside the search box; it cannot be mapped to θ")
            parts.append(_inverse(val, self.floor(name), lo, self._hi(name) if name in _CHANNEL else
                                  float(self._hi(name)[0])).reshape(-1))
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
            lo = self.box[name][0]
            val = _forward(theta[..., sl], self.floor(name), lo, self._hi(name).to(theta.dtype))
            kw[name] = val if name in _CHANNEL else val[..., 0]
        if "kb" in kw:
            kw["kb"] = self._kb(kw["kb"])
        for name in GAIN_NAMES:
            if name in kw:
                continue
            if name == "kb":
                kw[name] = self.start.kb  # fixed bounds (None: the scenario's)
                continue
            if name == "zeta_m" and self.start.zeta_m is None:
                kw[name] = None  # tied to ζ by SPEC §3.5
                continue
            if name in VARIANT_NAMES and getattr(self.start, name) is None:
                kw[name] = None  # not a parameter of this controller structure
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
            lo, hi = self.box[name][0], self._hi(name)
            u = torch.rand(count, self.size(name), generator=generator, dtype=torch.float64)
            u = u.clamp(1e-6, 1 - 1e-6)
            d = torch.exp(math.log(lo) + u * (torch.log(hi) - math.log(lo)))
            cols.append(_inverse(self.floor(name) + d, self.floor(name), lo, hi))
        return torch.cat(cols, dim=1) if cols else torch.zeros(count, 0, dtype=torch.float64)

    def describe(self, theta: torch.Tensor) -> dict[str, float]:
        """{label: gain value} for a θ (dim,), for logs."""
        g = self.to_gains(theta.detach())
        out = {}
        for name, sl in self.layout():
            val = self._kb_scale(g) if name == "kb" else getattr(g, name)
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
    return dataclasses.replace(gains, c=c)
