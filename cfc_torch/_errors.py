"""Error types. Every one is a ValueError naming the field, the value and the fix."""

from __future__ import annotations

__all__ = ["CFCError", "GainsError", "ScenarioError", "NoiseError", "InfeasibleScenarioError"]


class CFCError(ValueError):
    """Base class of cfc_torch's input errors."""


class GainsError(CFCError):
    """Bad design gains."""


class ScenarioError(CFCError):
    """Bad scenario: plant, bounds, dead zone, reference or initial state."""


class NoiseError(CFCError):
    """Noise of the wrong shape, dtype or device, or bad seed / path count."""


class InfeasibleScenarioError(ScenarioError):
    """A constraint bound is <= 0 somewhere on the horizon, so no trajectory can satisfy it."""
