"""jaxilc: differentiable SQP-based iterative learning control in JAX.

Importing jaxilc turns on ``jax_enable_x64`` for the whole process: the QP solvers work in
float64, and every array jaxilc makes is float64. A call with it switched off again raises a
``RuntimeError`` that says so, instead of computing in float32.
"""

import jax

jax.config.update("jax_enable_x64", True)

from jaxilc import executors as executors
from jaxilc import qp as qp
from jaxilc._classic import GradientILC as GradientILC
from jaxilc._classic import HeuristicILC as HeuristicILC
from jaxilc._classic import LawState as LawState
from jaxilc._classic import ModelFreeILC as ModelFreeILC
from jaxilc._classic import ModelFreeState as ModelFreeState
from jaxilc._classic import NormOptimalILC as NormOptimalILC
from jaxilc._classic import frequency_condition as frequency_condition
from jaxilc._classic import lifted_convergence as lifted_convergence
from jaxilc._classic import lifted_gain as lifted_gain
from jaxilc._persist import SavedState as SavedState
from jaxilc._persist import load_state as load_state
from jaxilc._persist import save_state as save_state
from jaxilc._policy import SQPILC as SQPILC
from jaxilc._policy import ILCState as ILCState
from jaxilc._policy import Policy as Policy
from jaxilc._policy import StepInfo as StepInfo
from jaxilc._policy import model_jacobian as model_jacobian
from jaxilc._problem import TrackingProblem as TrackingProblem
from jaxilc._robust import Uncertainty as Uncertainty
from jaxilc._robust import estimate_uncertainty as estimate_uncertainty
from jaxilc._run import ILCResult as ILCResult
from jaxilc._run import RejectedStepsWarning as RejectedStepsWarning
from jaxilc._run import run as run
from jaxilc._schedules import constant as constant
from jaxilc._schedules import per_iteration as per_iteration
from jaxilc._schedules import power_decay as power_decay
from jaxilc._solver import Path as Path
from jaxilc._solver import QPSolver as QPSolver
from jaxilc._status import Status as Status
from jaxilc._study import RMSSummary as RMSSummary
from jaxilc._study import StudyResult as StudyResult
from jaxilc._study import study as study
from jaxilc._study import summarize as summarize
from jaxilc._sweep import SweepResult as SweepResult
from jaxilc._sweep import load_sweep as load_sweep
from jaxilc._sweep import sweep as sweep
from jaxilc._tune import Evaluation as Evaluation
from jaxilc._tune import TuneResult as TuneResult
from jaxilc._tune import TuningObjective as TuningObjective
from jaxilc._tune import tune as tune
from jaxilc._version import __version__ as __version__

# the public names, by what a user does with them
__all__ = [  # noqa: RUF022 (grouped by use, not sorted)
    # the problem and the policies
    "TrackingProblem", "Policy", "SQPILC", "ILCState", "StepInfo", "model_jacobian",
    "GradientILC", "NormOptimalILC", "HeuristicILC", "ModelFreeILC", "LawState", "ModelFreeState",
    "lifted_gain", "lifted_convergence", "frequency_condition",
    # step sizes
    "power_decay", "constant", "per_iteration",
    # running: one run, a batched study, a sweep on disk, one experiment at a time
    "run", "ILCResult", "Status", "RejectedStepsWarning",
    "study", "StudyResult", "RMSSummary", "summarize",
    "sweep", "SweepResult", "load_sweep", "executors",
    "save_state", "load_state", "SavedState",
    # constraints that hold on the machine
    "Uncertainty", "estimate_uncertainty",
    # tuning by gradient through the loop
    "tune", "TuningObjective", "TuneResult", "Evaluation",
    # the QP solver's settings and which path solved a QP; the QP itself in jaxilc.qp
    "QPSolver", "Path", "qp",
]
