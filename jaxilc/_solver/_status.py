"""What a QP solve reports: its outcome (:class:`QPStatus`) and the path that solved it
(:class:`Path`). The codes of a whole ILC step, which add the loop's own outcomes on top of
these, are :class:`jaxilc.Status`."""

from __future__ import annotations

import enum


class Path(enum.IntEnum):
    """Which solver path solved a QP (``StepInfo.qp_path``, ``ILCResult.qp_path``)."""

    ACTIVE_SET = 0  #: the active-set method, hot-started from the previous QP
    INTERIOR_POINT = 1  #: an interior-point crash start, then the active-set method from it
    HOST = 2  #: a host backend (ProxSuite or qpsolvers) through a callback
    NONE = 3  #: no QP: a law's own step (gradient, norm-optimal, heuristic, model-free)


class QPStatus(enum.IntEnum):
    """The outcome of one QP solve (:func:`jaxilc.qp.solve_qp`); ``QPStatus(code).message``
    says what it means. Every code but ``SOLVED`` means the solution must not be used."""

    SOLVED = 0  #: solved to the solver's tolerance
    MAX_ITER = 1  #: the solver reached its iteration limit
    PRIMAL_INFEASIBLE = 2  #: no point satisfies the rows
    DUAL_INFEASIBLE = 3  #: unbounded below
    SOLVER_ERROR = 4  #: the solver failed otherwise or returned non-finite values

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    QPStatus.SOLVED: "QP solved to the solver's tolerance",
    QPStatus.MAX_ITER: "the QP solver reached its iteration limit (QPSolver.max_iter)",
    QPStatus.PRIMAL_INFEASIBLE: "the QP has no feasible point (limits or workspace cannot be met from this input)",
    QPStatus.DUAL_INFEASIBLE: "the QP is unbounded (its Hessian is not positive definite along a free direction)",
    QPStatus.SOLVER_ERROR: "the QP solver failed (an exception, non-finite output, or a Hessian that is not "
    "positive definite or an active set larger than QPSolver.max_active for the active-set backend)",
}
