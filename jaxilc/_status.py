"""What one ILC step reports: the QP's outcome (:class:`~jaxilc.qp.QPStatus`, the same codes)
and, on top of it, the loop's own outcomes, each with a message for people."""

from __future__ import annotations

import enum

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._solver._status import QPStatus


class Status(enum.IntEnum):
    """Per-iteration status codes reported by a policy's step and by :func:`jaxilc.run`;
    ``Status(code).message`` says what happened and what it means for the step. The first
    five are the :class:`~jaxilc.qp.QPStatus` codes of the step's QP (a law that solves no QP
    reports ``SOLVED`` for a step taken, and :attr:`~jaxilc.Path.NONE` as its path); the
    others are the loop's."""

    SOLVED = QPStatus.SOLVED  #: QP solved, step taken
    MAX_ITER = QPStatus.MAX_ITER  #: QP solver hit its iteration limit; step rejected
    PRIMAL_INFEASIBLE = QPStatus.PRIMAL_INFEASIBLE  #: QP infeasible (e.g. workspace unreachable); step rejected
    DUAL_INFEASIBLE = QPStatus.DUAL_INFEASIBLE  #: QP unbounded; step rejected
    SOLVER_ERROR = QPStatus.SOLVER_ERROR  #: solver failed otherwise or returned non-finite values; step rejected
    BAD_MEASUREMENT = 5  #: measurement had NaN/inf (failed experiment); step rejected
    CONVERGED = 6  #: ``||Δz*|| < tol`` reached earlier; state frozen, no step
    ROBUST_INFEASIBLE = 7  #: only the zero step keeps every machine of the uncertainty set inside; rejected

    @property
    def message(self) -> str:
        if self == Status.SOLVED:
            return f"{QPStatus.SOLVED.message} (or a law that solves none took its step); the step was taken"
        if self.name in QPStatus.__members__:
            return f"{QPStatus[self.name].message}; step rejected, the input is repeated"
        return _MESSAGES[self]

    @staticmethod
    def rejected(codes) -> np.ndarray:
        """Which of ``codes`` (e.g. ``result.status``, any shape) are rejected steps: every
        code but ``SOLVED`` and ``CONVERGED`` (the input stayed where it was). A numpy array
        of booleans; inside ``jit`` (traced codes) a JAX array."""
        taken = (Status.SOLVED, Status.CONVERGED)
        if isinstance(codes, jax.core.Tracer):
            return ~jnp.isin(codes, jnp.asarray(taken, jnp.int32))
        return ~np.isin(np.asarray(codes), taken)


_MESSAGES = {
    Status.BAD_MEASUREMENT: "the measurement contains NaN or inf (a failed experiment); step "
    "rejected, the input is repeated",
    Status.CONVERGED: "the run converged earlier (step norm below tol); the state is frozen",
    Status.ROBUST_INFEASIBLE: "no step other than the zero step is sure to keep the next output inside the "
    "workspace for every machine of the uncertainty set (the tube is narrower than twice the noise bound, "
    "the margin does not scale with the step, or at the tube's edge the model cannot push back faster than "
    "the error bound grows); step rejected, the input is repeated",
}
