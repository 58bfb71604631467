"""The solvers inside XLA: the hot-started active-set method, and the interior-point crash
start it hands a QP to where the active set moves too much or overflows its slots."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxilc import _linalg
from jaxilc._qp import QP, QPSolution
from jaxilc._solver import _active_set, _interior_point
from jaxilc._solver._active_set import WorkingSet, empty_working_set, slots
from jaxilc._solver._backend import Backend
from jaxilc._solver._rows import Setup, setup
from jaxilc._solver._status import Path


class InsideState(NamedTuple):
    """What the solvers inside XLA keep between the QPs of a run: the set-up of the QPs'
    shared ``P`` and rows (``None`` when they change, or with ``scaling``), the last QP's
    final active set and its factor (the next QP's hot start; ``None`` without a kept
    set-up or ``warm_start``), and how many rows entered or left the active set at the
    last solve (``"auto"``'s choice of path)."""

    setup: Setup | None
    working_set: WorkingSet | None
    moved: jax.Array


class InsideXLA(Backend):
    """``"auto"``, ``"active_set"`` and ``"interior_point"``: exact to round-off, for a
    positive definite ``P`` (see :class:`~jaxilc.QPSolver`)."""

    in_xla = True

    def init(self, cfg, qp, bands):
        moved = jnp.zeros((), jnp.int32)
        if qp is None or cfg.scaling:
            return InsideState(None, None, moved)
        kept = setup(qp, bands, gram=True)
        if not cfg.warm_start:
            return InsideState(kept, None, moved)
        return InsideState(kept, _no_rows(cfg, qp, kept), moved)

    def solve(self, cfg, bands, qp, warm, state, active):
        if cfg.scaling and state.setup is not None:
            raise ValueError("a kept set-up describes the QP as given, not its Ruiz-scaled copy: make the state "
                             "and solve with QPSolver(..., scaling=False)")
        sol, code, iters, working_set, path = xla_solve(cfg, bands, qp, warm, state.setup, active,
                                                        state.working_set, state.moved)
        new = InsideState(state.setup, None if state.working_set is None else working_set,
                          moved_rows(warm.z, sol.z))
        return sol, code, iters, new, path


def moved_rows(before: jax.Array, after: jax.Array) -> jax.Array:
    """How many rows are active (nonzero multiplier) in one of ``before``, ``after`` only."""
    def active(z):
        return jnp.abs(z) > 1e-9 * jnp.max(jnp.abs(z), initial=0.0)

    return jnp.sum(active(before) != active(after)).astype(jnp.int32)


def xla_solve(cfg, bands, qp: QP, warm: QPSolution, kept, active, start, moved):
    """A solver inside XLA: ``(solution, code, iterations, working set, path)``."""
    n, n_eq, m = qp.q.shape[0], qp.b.shape[0], qp.l.shape[0]
    kept = setup(qp, bands) if kept is None else kept
    warm_z = jnp.concatenate([warm.y, warm.z, warm.z_box])
    if not cfg.warm_start:
        warm_z = jnp.zeros_like(warm_z)
    switch = max(16, n // 8) if cfg.switch is None else cfg.switch
    solve = functools.partial(_active_set.solve, bands=bands, rtol=cfg.tolerance)
    every_row = slots(n, n_eq + m + n, n)
    if cfg.backend != "interior_point" and slots(n, n_eq + m + n, cfg.max_active) >= every_row:
        # a slot for every row that can be active: the active set cannot overflow, and on a QP
        # this small an interior-point solve saves little (nor is it compiled)
        x, z, code, iters, working_set = solve(qp, warm_z, kept, active, start=start, max_iter=int(cfg.max_iter),
                                               max_active=cfg.max_active)
        sol = QPSolution(x, z[:n_eq], z[n_eq : n_eq + m], z[n_eq + m :])
        return sol, code, iters, working_set, jnp.zeros((), jnp.int32)
    if cfg.backend == "interior_point":
        working_set = _no_rows(cfg, qp, kept) if start is None else start
        x, z, code, iters = jnp.zeros_like(qp.q), jnp.zeros_like(warm_z), jnp.int32(_active_set.SOLVED), jnp.int32(0)
        handed = active
    else:
        first, budget = ((active & (moved <= switch), min(int(cfg.max_iter), 2 * switch)) if cfg.backend == "auto"
                         else (active, int(cfg.max_iter)))
        x, z, code, iters, working_set = solve(qp, warm_z, kept, first, start=start, max_iter=budget,
                                               max_active=cfg.max_active)
        handed = active & (~first | ((code == _active_set.SLOTS) & (cfg.max_active is None))
                           | ((code == _active_set.MAX_ITER) & (budget < cfg.max_iter)))

    def interior(state, qp, kept):
        *_, ws = state
        z0, taken = _interior_point.crash_start(qp, kept, bands)
        x, z, code, iters, full = solve(qp, z0, kept, jnp.ones((), bool), max_iter=int(cfg.max_iter),
                                        max_active=every_row)
        return x, z, code, taken + iters, _fit(full, ws)

    x, z, code, iters, working_set = _linalg.where_needed(interior, one_by_one=True)(
        handed, (x, z, code, iters, working_set), qp, kept)
    sol = QPSolution(x, z[:n_eq], z[n_eq : n_eq + m], z[n_eq + m :])
    return sol, code, iters, working_set, handed.astype(jnp.int32) * Path.INTERIOR_POINT


def _no_rows(cfg, qp: QP, kept: Setup) -> WorkingSet:
    """An empty working set in ``cfg``'s slots for ``qp``, with room for ``Y`` where the
    set-up ``kept`` has no Gram matrix."""
    n = qp.q.shape[0]
    k = slots(n, qp.b.shape[0] + qp.l.shape[0] + n, cfg.max_active)
    return empty_working_set(k, None if kept.gram is not None else n, qp.q.dtype)


def _fit(full: WorkingSet, like: WorkingSet) -> WorkingSet:
    """The working set ``full`` in ``like``'s slots (its used slots lead), or none where
    it has more rows than they hold."""
    k = like.idx.shape[0]
    fits = jnp.sum(full.idx >= 0) <= k
    cut = lambda a, b: None if b is None else jnp.where(fits, a[:k], b)
    return WorkingSet(jnp.where(fits, full.idx[:k], -1), cut(full.side, like.side),
                      cut(full.s_diag, jnp.zeros_like(like.s_diag)),
                      jnp.where(fits, full.L[:k, :k], jnp.eye(k, dtype=like.L.dtype)),
                      None if like.Y is None else cut(full.Y, jnp.zeros_like(like.Y)))
