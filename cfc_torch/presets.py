"""The paper's two examples (SPEC §5, tables I-III), as scenarios with `.paper_gains`."""

from __future__ import annotations

import torch

from .deadzone import DeadZone
from .gains import Gains
from .plant import Plant
from .scenario import InitialState, Scenario
from .signals import SumOfSines, sines

__all__ = ["paper_example_1", "paper_example_2", "example_1_drift", "example_1_diffusion",
           "example_2_drift", "example_2_diffusion", "PRESETS"]


def example_1_drift(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """f + d of table I (erratum E1: the chain terms are x2, x3). x: (paths, 3) -> (paths, 3)."""
    x1, x2, x3 = x.unbind(-1)
    return torch.stack(
        [
            0.2 * (x2 + x3) + torch.cos(x2),
            0.1 * torch.cos((x1 + x3) * x2) + torch.sin(x1 * x3),
            x2 * x3 + torch.sin(x2) * torch.cos(x1),
        ],
        dim=-1,
    )


def example_1_diffusion(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """h of table I, one Wiener channel. x: (paths, 3) -> (paths, 3, 1)."""
    x1, x2, x3 = x.unbind(-1)
    return torch.stack([0.3 * (0.2 + torch.sin(x1)), 0.3 * x1 * x2, 0.1 * (1.0 + torch.cos(x3))], dim=-1)[..., None]


def example_2_drift(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Eq. (72), the manipulator with a brushed DC motor, minus chain terms and u. x: (paths, 3) -> (paths, 3)."""
    x1, x2, x3 = x.unbind(-1)
    return torch.stack(
        [
            0.2 * torch.sin(x1 * x2 * x3),
            -2.0 * torch.sin(x1) - x2 + 0.2 * torch.cos(x2 * x3),
            -2.0 * x2 - x3 + x3 * torch.cos(x1 * x2),
        ],
        dim=-1,
    )


def example_2_diffusion(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """h of eq. (72), one Wiener channel. x: (paths, 3) -> (paths, 3, 1)."""
    x1, x2, x3 = x.unbind(-1)
    return torch.stack([0.15 * torch.cos(x1), torch.sin(0.4 * x1 * x2), 0.1 * torch.sin(x3)], dim=-1)[..., None]


def paper_example_1() -> Scenario:
    """Section V.A, the numerical example (table II). With the paper's gains |x_3| breaks kc_3."""
    return Scenario(
        name="paper-example-1",
        plant=Plant(drift=example_1_drift, diffusion=example_1_diffusion, n=3, r=1, name="paper example 1"),
        reference=sines([0.0], [0.4], [1.0]),
        kc=sines([4.0, 4.0, 6.5], [0.3, 1.0, 2.0], [0.22, 1.0, 2.0]),
        kb=sines([3.4, 3.9, 6.5], [0.2, 0.9, 1.0], [1.0, 1.0, 2.0]),
        dead_zone=DeadZone(c_r=0.4, c_l=-1.9, m_r=1.0, m_l=1.2),
        initial=InitialState(x=[0.01, 0.01, 0.01], theta=[0.25, 1.1, 0.5], r=[0.1, 0.1, 0.1]),
        paper_gains=Gains(c=[5.7] * 3, a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3, zeta=20.0),
        notes="SPEC §7: with the paper's gains |x_3| exceeds kc_3 on ~98% of 30 s paths.",
    )


def paper_example_2(*, kc3_offset: float = 2.0) -> Scenario:
    """Section V.B, the single-link manipulator (table III).

    The printed kc_3 = 2 + 2 sin 2t reaches 0 at t = 3π/4 + kπ: no trajectory can satisfy it.
    The preset keeps it for reproduction (allow_infeasible=True, results carry the warning);
    ``kc3_offset`` > 2 gives the amended, feasible example (e.g. 4.5: kc_3 = 4.5 + 2 sin 2t).
    """
    infeasible = kc3_offset <= 2.0
    return Scenario(
        name="paper-example-2" if infeasible else f"paper-example-2-kc3-{kc3_offset:g}",
        plant=Plant(drift=example_2_drift, diffusion=example_2_diffusion, n=3, r=1, name="paper example 2"),
        reference=SumOfSines(offset=[0.0], amplitude=[[1.0, 0.2]], omega=[[0.2, 1.0]], phase=[[0.0, 0.0]]),
        kc=sines([2.0, 2.5, kc3_offset], [0.1, 1.0, 2.0], [1.0, 1.0, 2.0]),
        kb=sines([1.6, 1.5, 2.0], [-0.1, 0.5, 1.0], [1.0, 1.0, 2.0]),
        dead_zone=DeadZone(c_r=1.0, c_l=-3.0, m_r=1.5, m_l=2.0),
        initial=InitialState(x=[0.0, 0.1, 0.1], theta=[0.25, 1.1, 0.5], r=[0.1, 1.0, 0.1]),
        paper_gains=Gains(c=[5.0] * 3, a=[7.0] * 3, gamma=[1.0] * 3, sigma=[1.0, 1.2, 1.4], zeta=25.0),
        allow_infeasible=infeasible,
        notes=("SPEC §7: kc_3 = 2 + 2 sin 2t reaches 0 at t = 3π/4 + kπ (infeasible); with the paper's gains "
               "ξ_3 crosses its barrier within 1 s on most paths.") if infeasible else "amended kc_3 offset",
    )


PRESETS = {"paper-example-1": paper_example_1, "paper-example-2": paper_example_2}
