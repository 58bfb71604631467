"""The QP under each SQP-ILC step, for those who build, scale or solve their own.

A policy builds and solves these itself; this namespace is for studying a step's QP, timing
a backend on it, or solving a QP of one's own with the same differentiable solvers::

    import jaxilc
    qp = jaxilc.qp.build_condensed(problem, u, p, y, F, R)
    solution, status, iterations = jaxilc.qp.solve_qp(qp, "proxsuite")
"""

from jaxilc._qp import (
           QP,
           QPSolution,
           build_condensed,
           build_full,
           ruiz_equilibrate,
           unscale_solution,
)
from jaxilc._solver import QPStatus, solve_qp

__all__ = ["QP", "QPSolution", "QPStatus", "build_condensed", "build_full", "ruiz_equilibrate", "solve_qp",
           "unscale_solution"]
