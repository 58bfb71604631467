""":func:`solve_qp`, the one entry: Ruiz scaling around the differentiable solve, and the
checks of what comes back."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxilc._qp import QP, QPSolution, ruiz_equilibrate, scale_solution, unscale_solution
from jaxilc._solver import _active_set
from jaxilc._solver._active_set import Bands, Setup
from jaxilc._solver._config import QPSolver, as_solver
from jaxilc._solver._status import QPStatus
from jaxilc._solver._vjp import solve_diff


def solve_qp(
    qp: QP,
    solver: QPSolver | str = "proxsuite",
    warm: QPSolution | None = None,
    *,
    kept: Setup | None = None,
    bands: Bands | None = None,
    active=None,
):
    """Solve ``qp`` (a :class:`QP` of arrays, maybe vmapped).

    Returns ``(solution, status, iterations)``: a :class:`QPSolution`, a :class:`QPStatus`
    code (int32) and the solver's iteration count. Differentiable (see module docstring);
    ``warm`` is a starting guess and carries no gradient. A failed solve is reported in
    ``status``; its solution must not be used as a step.

    For the ``"active_set"`` backend: ``kept`` is :func:`setup` of an earlier QP
    with the same ``P`` and rows (computed here otherwise), ``bands`` declares banded
    leading rows of ``C`` (:class:`Bands`). ``active`` (bool, default True) skips the solve
    where False: the solution is zeros, no solver iteration is spent on it.
    """
    sol, status, iters, _, _ = solve_qp_from(qp, solver, warm, kept=kept, bands=bands, active=active)
    return sol, status, iters


def solve_qp_from(qp: QP, solver, warm=None, *, kept=None, bands=None, active=None, start=None, moved=None):
    """:func:`solve_qp` that also starts from, and returns, a :class:`WorkingSet` (the
    backends inside XLA with a ``kept`` set-up: the previous QP's final active set and
    its factor; ``None`` otherwise, and for the other backends), and the :class:`Path` that
    solved it. ``moved``: how many rows entered or left the previous QP's active set (the
    ``"auto"`` backend's choice of path; default 0)."""
    cfg = as_solver(solver)
    if cfg.scaling and (kept is not None or bands is not None or start is not None):
        raise ValueError(
            "kept, bands and start describe the QP as given, not its Ruiz-scaled copy: "
            "pass them with QPSolver(..., scaling=False)"
        )
    if warm is None:
        warm = QPSolution.zeros_like(qp)
    active = jnp.ones((), bool) if active is None else jnp.asarray(active, bool)
    moved = jnp.zeros((), jnp.int32) if moved is None else jnp.asarray(moved, jnp.int32)
    return _solve_jitted(cfg, bands, qp, warm, kept, active, start, moved)


@functools.partial(jax.jit, static_argnums=(0, 1))  # a loop of eager calls compiles once
def _solve_jitted(cfg, bands, qp, warm, kept, active, start, moved):
    warm = jax.lax.stop_gradient(warm)
    if kept is not None:
        kept = jax.lax.stop_gradient(kept)
    if start is not None:
        start = jax.lax.stop_gradient(start)
    if cfg.scaling:  # the solver sees the equilibrated QP; the answer is mapped back exactly
        qp, scaling = ruiz_equilibrate(qp)
        warm = scale_solution(warm, scaling)
    sol, status, iters, working_set, path = solve_diff(cfg, bands, qp, warm, kept, active, start, moved)
    if cfg.scaling:
        sol = unscale_solution(sol, scaling)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in sol]))
    status = status.astype(jnp.int32)
    ok = finite & (status != _active_set.SLOTS)  # more active rows than the slots the user gave
    status = jnp.where(ok, status, jnp.int32(QPStatus.SOLVER_ERROR))
    return sol, status, iters.astype(jnp.int32), working_set, path.astype(jnp.int32)
