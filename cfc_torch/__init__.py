"""cfc_torch: the differentiable, batched stochastic closed loop of adaptive fuzzy
command-filtered control with time-varying all-state constraints and dead-zone input.

Public names are re-exported here; every other module is an implementation detail.
"""

from . import presets as presets
from ._adjoint import release_workspace as release_workspace
from ._errors import CFCError as CFCError
from ._errors import GainsError as GainsError
from ._errors import InfeasibleScenarioError as InfeasibleScenarioError
from ._errors import NoiseError as NoiseError
from ._errors import ScenarioError as ScenarioError
from .barrier import BarrierBounds as BarrierBounds
from .barrier import sampled_loop_limit as sampled_loop_limit
from .deadzone import DeadZone as DeadZone
from .design import Design as Design
from .design import load_design as load_design
from .filters import FirstOrderFilter as FirstOrderFilter
from .filters import ImplicitLevantFilter as ImplicitLevantFilter
from .filters import LevantFilter as LevantFilter
from .fuzzy import FuzzyBasis as FuzzyBasis
from .gains import Gains as Gains
from .laws import ControllerOptions as ControllerOptions
from .noise import make_noise as make_noise
from .plant import Plant as Plant
from .result import EngineInfo as EngineInfo
from .result import EngineKind as EngineKind
from .result import Metrics as Metrics
from .result import PathStatus as PathStatus
from .result import Result as Result
from .scenario import InitialState as InitialState
from .scenario import Scenario as Scenario
from .signals import FunctionSignal as FunctionSignal
from .signals import SumOfSines as SumOfSines
from .signals import constant as constant
from .signals import sines as sines
from .simulate import ScenarioWarning as ScenarioWarning
from .simulate import simulate as simulate
from .stats import clopper_pearson_upper as clopper_pearson_upper
from .stats import pass_probability as pass_probability
from .stats import pass_probability_at_rate as pass_probability_at_rate
from .stats import paths_needed as paths_needed
from .stats import tail_exceedance as tail_exceedance
from .variants import ControllerVariant as ControllerVariant
from .variants import DisturbanceObserver as DisturbanceObserver
from .variants import IntegralAction as IntegralAction
from .variants import WeightVectorFuzzy as WeightVectorFuzzy
from .variants import variant_from_dict as variant_from_dict

__version__ = "0.1.0"  # the one place of the version (pyproject and tuning read it)
