"""tuning: the autotuner, verification and command line on top of cfc_torch.

Data flows one way: scenario + gains -> simulate -> cost / verify -> checks -> optimise -> select -> report.
Modules: settings (TunerSettings, RiskConstraint), params (the design space), cost, gradient (the
minibatch gradient), checks (the check batch and the pass rule), optimise (the loop), select (the
held-out claim), random_search, run (the job pipeline), cli, config, report, plots, io, seeds.
Public names are re-exported here.
"""

from cfc_torch import __version__ as __version__  # one version for both packages

from .config import Config as Config
from .config import ConfigError as ConfigError
from .config import load_config as load_config
from .cost import CostValue as CostValue
from .cost import CostWeights as CostWeights
from .cost import cost as cost
from .cost import performance as performance
from .checks import CheckEntry as CheckEntry
from .optimise import TuneResult as TuneResult
from .optimise import TunerState as TunerState
from .optimise import TuningInterrupted as TuningInterrupted
from .optimise import tune as tune
from .params import GainSpace as GainSpace
from .params import ParamError as ParamError
from .params import barrier_limits as barrier_limits
from .select import FinalOutcome as FinalOutcome
from .select import select_and_verify as select_and_verify
from .settings import RiskConstraint as RiskConstraint
from .settings import TunerSettings as TunerSettings
from .random_search import random_search as random_search
from .report import comparison_table as comparison_table
from .seeds import role_range as role_range
from .seeds import seed_for as seed_for
from .verify import VerificationReport as VerificationReport
from .verify import VerificationSettings as VerificationSettings
from .verify import verify as verify
from .verify import verify_population as verify_population
