"""Tuning for jaxflex: differentiable costs, a gradient tuner, batched sweeps and baselines.

Built only on jaxflex's public API (``import jaxflex as jf``). The pass criteria are
``jf.Spec`` (re-exported as ``tuning.Spec``), shared by the tuning cost and Monte Carlo.
"""

from jaxflex import Spec as Spec

from . import export as export
from . import gradient as gradient
from . import structures as structures
from .cost import CostTerms as CostTerms
from .cost import Evaluation as Evaluation
from .cost import aggregate as aggregate
from .cost import cost_terms as cost_terms
from .cost import evaluate as evaluate
from .cost import evaluate_batch_plants as evaluate_batch_plants
from .cost import evaluate_trajectory as evaluate_trajectory
from .cost import simulate_response as simulate_response
from .cost import soft_settle_time as soft_settle_time
from .cost import total_cost as total_cost
from .cost import voltage_penalty as voltage_penalty
from .montecarlo import MonteCarloResult as MonteCarloResult
from .montecarlo import build_plants as build_plants
from .montecarlo import monte_carlo as monte_carlo
from .montecarlo import robust_cost as robust_cost
from .montecarlo import robust_evaluate as robust_evaluate
from .montecarlo import screen as screen
from .problem import CostWeights as CostWeights
from .problem import TuningProblem as TuningProblem
from .problem import default_problem as default_problem
from .sampling import DEFAULT_RELATIVE as DEFAULT_RELATIVE
from .sampling import PRESETS as PRESETS
from .sampling import Samples as Samples
from .sampling import Uncertainty as Uncertainty
from .sampling import sample as sample
from .space import Leaf as Leaf
from .space import Space as Space
from .space import gain_space as gain_space
from .step import Stepper as Stepper
from .step import TunerState as TunerState
from .structures import slew_problem as slew_problem
from .structures import structure_space as structure_space
from .sweep import SweepResult as SweepResult
from .sweep import sweep as sweep
from .tuner import TuneResult as TuneResult
from .tuner import summarize as summarize
from .tuner import tune as tune
