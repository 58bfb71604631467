"""The precision-motion-stage case study: simulator, letter-'r' target, the paper's problem.

Work in progress (the issue "The precision-motion-stage case study"): identification
data are in ``jaxilc.stage._data``; the trained LM/NL1/NL2, ``load_model`` and the
initial inputs are not here yet.
"""

from jaxilc.stage._simulator import DT as DT
from jaxilc.stage._simulator import StageParams as StageParams
from jaxilc.stage._simulator import simulator as simulator
from jaxilc.stage._target import letter_r as letter_r

WORKSPACE = ((-0.01, -0.01), (0.01, 0.01))  #: the stage's usable box for the tool tip, m


def problem(n: int = 314):
    """The paper's problem on the letter 'r': Qa = 1e6·I, Ra = 1e-2·I, v/a/j limits
    2 m/s, 2 m/s², 500 m/s³, the :data:`WORKSPACE` box, dt = 1/400 s."""
    import jaxilc

    return jaxilc.TrackingProblem(
        letter_r(n), DT, Qa=1e6, Ra=1e-2, v_max=2.0, a_max=2.0, j_max=500.0, workspace=WORKSPACE
    )
