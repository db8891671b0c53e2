"""A design: the gains (with their barrier bounds) and the controller structure they belong to.

The structure is the scenario's (`ControllerOptions.variant`); a gains file records it beside
the gains, so that a file alone says which controller its numbers are for. `Design` pairs the
two, `Design.from_dict` reads a file, and `Design.scenario` puts the structure into a scenario.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from ._errors import GainsError
from .gains import Gains
from .scenario import Scenario
from .variants import ControllerVariant, variant_from_dict

__all__ = ["Design", "load_design"]


@dataclass(frozen=True, eq=False)
class Design:
    """Gains and the controller structure they are for.

    Attributes:
        gains: the design gains (`Gains`, with their barrier bounds and the variant's parameters).
        variant: the controller variant (`cfc_torch.variants`), None for the paper's structure.
    """

    gains: Gains
    variant: ControllerVariant | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.gains, Gains):
            raise GainsError(f"Design.gains is a {type(self.gains).__name__}; give cfc_torch.Gains")
        if self.variant is not None and not isinstance(self.variant, ControllerVariant):
            raise GainsError(f"Design.variant = {self.variant!r}; give None (the paper's structure) or a controller "
                             "variant, e.g. cfc_torch.IntegralAction()")

    def scenario(self, base: Scenario) -> Scenario:
        """``base`` with this design's controller structure (everything else kept)."""
        if base.options.variant == self.variant:
            return base
        return base.with_controller(variant=self.variant)

    def to_dict(self) -> dict[str, Any]:
        """`Gains.to_dict` with the structure under "controller" (absent for the paper's structure, so
        that such a file reads as it always has)."""
        out = self.gains.to_dict()
        if self.variant is not None:
            out["controller"] = self.variant.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Design:
        """From a gains dict, or a cfc-tune ``gains.json`` object (its "gains" entry is used).

        Its "controller" entry ({"variant": name, ...settings}) gives the structure; without one
        the design is the paper's structure.
        """
        if isinstance(data, dict) and isinstance(data.get("gains"), dict):
            data = data["gains"]
        if not isinstance(data, dict):
            raise GainsError(f"gains JSON must be an object, got {type(data).__name__}")
        return cls(gains=Gains.from_dict(data), variant=variant_from_dict(data.get("controller")))


def load_design(text: str) -> Design:
    """A `Design` from the text of a gains JSON file (a cfc-tune gains.json or a bare gains dict)."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise GainsError(f"gains JSON does not parse: {exc}") from exc
    return Design.from_dict(data)
