"""The unknown actuator dead zone, eq. (2)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ._errors import ScenarioError

__all__ = ["DeadZone"]


@dataclass(frozen=True, kw_only=True)
class DeadZone:
    """u = D(v), eq. (2):

        u = m_r (v - c_r)  if v >= c_r;   0  if c_l < v < c_r;   m_l (v - c_l)  if v <= c_l

    Needs c_r > 0 > c_l and slopes m_r, m_l > 0. Unknown to the controller.
    """

    c_r: float
    c_l: float
    m_r: float
    m_l: float

    def __post_init__(self) -> None:
        checks = (
            ("c_r", self.c_r > 0, "> 0"),
            ("c_l", self.c_l < 0, "< 0"),
            ("m_r", self.m_r > 0, "> 0"),
            ("m_l", self.m_l > 0, "> 0"),
        )
        for name, ok, want in checks:
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or not ok:
                raise ScenarioError(f"DeadZone.{name} = {value!r}; eq. (2) needs {name} {want} (a finite float)")

    def __call__(self, v: torch.Tensor) -> torch.Tensor:
        """v: any shape -> u of the same shape. All branches are linear, so where() is NaN-safe."""
        right = self.m_r * (v - self.c_r)
        left = self.m_l * (v - self.c_l)
        return torch.where(v >= self.c_r, right, torch.where(v <= self.c_l, left, torch.zeros_like(v)))
