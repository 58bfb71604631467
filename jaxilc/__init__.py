"""jaxilc: differentiable SQP-based iterative learning control in JAX.

Importing jaxilc turns on ``jax_enable_x64``: the QP solver works in float64.
"""

import jax

jax.config.update("jax_enable_x64", True)

from jaxilc._classic import GradientILC as GradientILC  # noqa: E402
from jaxilc._classic import HeuristicILC as HeuristicILC  # noqa: E402
from jaxilc._classic import LawState as LawState  # noqa: E402
from jaxilc._classic import ModelFreeILC as ModelFreeILC  # noqa: E402
from jaxilc._classic import ModelFreeState as ModelFreeState  # noqa: E402
from jaxilc._classic import NormOptimalILC as NormOptimalILC  # noqa: E402
from jaxilc._classic import frequency_condition as frequency_condition  # noqa: E402
from jaxilc._classic import lifted_convergence as lifted_convergence  # noqa: E402
from jaxilc._policy import SQPILC as SQPILC  # noqa: E402
from jaxilc._policy import ILCState as ILCState  # noqa: E402
from jaxilc._policy import Policy as Policy  # noqa: E402
from jaxilc._policy import StepInfo as StepInfo  # noqa: E402
from jaxilc._policy import model_jacobian as model_jacobian  # noqa: E402
from jaxilc._problem import TrackingProblem as TrackingProblem  # noqa: E402
from jaxilc._qp import QP as QP  # noqa: E402
from jaxilc._qp import QPSolution as QPSolution  # noqa: E402
from jaxilc._qp import build_condensed as build_condensed  # noqa: E402
from jaxilc._qp import build_full as build_full  # noqa: E402
from jaxilc._qp import ruiz_equilibrate as ruiz_equilibrate  # noqa: E402
from jaxilc._qp import unscale_solution as unscale_solution  # noqa: E402
from jaxilc._run import ILCResult as ILCResult  # noqa: E402
from jaxilc._run import run as run  # noqa: E402
from jaxilc._schedules import constant as constant  # noqa: E402
from jaxilc._schedules import per_iteration as per_iteration  # noqa: E402
from jaxilc._schedules import power_decay as power_decay  # noqa: E402
from jaxilc._solver import QPSolver as QPSolver  # noqa: E402
from jaxilc._solver import Status as Status  # noqa: E402
from jaxilc._solver import solve_qp as solve_qp  # noqa: E402
from jaxilc._study import NOISE_STD as NOISE_STD  # noqa: E402
from jaxilc._study import RMSSummary as RMSSummary  # noqa: E402
from jaxilc._study import StudyResult as StudyResult  # noqa: E402
from jaxilc._study import study as study  # noqa: E402
from jaxilc._study import summarize as summarize  # noqa: E402
from jaxilc._tune import Evaluation as Evaluation  # noqa: E402
from jaxilc._tune import TuneResult as TuneResult  # noqa: E402
from jaxilc._tune import TuningObjective as TuningObjective  # noqa: E402
from jaxilc._tune import tune as tune  # noqa: E402

__version__ = "0.1.0"
