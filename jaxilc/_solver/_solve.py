""":func:`solve_qp`, the one entry: Ruiz scaling around the differentiable solve, and the
checks of what comes back."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxilc import _trees
from jaxilc._qp import QP, QPSolution, ruiz_equilibrate, scale_solution, unscale_solution
from jaxilc._solver import _active_set
from jaxilc._solver._config import QPSolver, as_solver
from jaxilc._solver._rows import Bands
from jaxilc._solver._status import QPStatus
from jaxilc._solver._vjp import solve_diff


def solve_qp(qp: QP, solver: QPSolver | str = "proxsuite", warm: QPSolution | None = None, *, state=None,
             bands: Bands | None = None, active=None):
    """Solve ``qp`` (a :class:`QP` of arrays, maybe vmapped).

    Returns ``(solution, status, iterations)``: a :class:`QPSolution`, a :class:`QPStatus`
    code (int32) and the solver's iteration count. Differentiable (see module docstring);
    ``warm`` is a starting guess and carries no gradient. A failed solve is reported in
    ``status``; its solution must not be used as a step.

    ``state``: the backend's state, from :meth:`QPSolver.init` (default: a fresh one, for a
    QP with nothing kept). ``bands`` declares banded leading rows of ``C`` (:class:`Bands`;
    read by the solvers inside XLA). ``active`` (bool, default True) skips the solve where
    False: the solution is zeros, no solver iteration is spent on it.
    """
    sol, status, iters, _, _ = solve_qp_from(qp, solver, warm, state=state, bands=bands, active=active)
    return sol, status, iters


def solve_qp_from(qp: QP, solver, warm=None, *, state=None, bands=None, active=None):
    """:func:`solve_qp` that also returns the backend's next state (to pass to the next QP
    of a run) and the :class:`Path` that solved it."""
    cfg = as_solver(solver)
    if cfg.scaling and bands is not None:
        raise ValueError("bands describe the QP as given, not its Ruiz-scaled copy: pass them with "
                         "QPSolver(..., scaling=False)")
    if warm is None:
        warm = QPSolution.zeros_like(qp)
    if state is None:
        state = cfg.init(None, bands)
    active = jnp.ones((), bool) if active is None else jnp.asarray(active, bool)
    sol, status, iters, new, path = _solve_jitted(cfg, bands, qp, warm, state, active)
    return sol, status, iters, _trees.restore(new, state), path


@functools.partial(jax.jit, static_argnums=(0, 1))  # a loop of eager calls compiles once
def _solve_jitted(cfg, bands, qp, warm, state, active):
    warm, state = jax.lax.stop_gradient((warm, state))
    if cfg.scaling:  # the solver sees the equilibrated QP; the answer is mapped back exactly
        qp, scaling = ruiz_equilibrate(qp)
        warm = scale_solution(warm, scaling)
    sol, status, iters, state, path = solve_diff(cfg, bands, qp, warm, state, active)
    if cfg.scaling:
        sol = unscale_solution(sol, scaling)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in sol]))
    status = status.astype(jnp.int32)
    ok = finite & (status != _active_set.SLOTS)  # more active rows than the slots the user gave
    status = jnp.where(ok, status, jnp.int32(QPStatus.SOLVER_ERROR))
    return sol, status, iters.astype(jnp.int32), state, path.astype(jnp.int32)
