r"""Dense QP solves from jitted JAX code, one backend a file behind one interface.

Backends:

- ``"active_set"`` (:mod:`._active_set`; the policy's default for the condensed form): a
  dual active-set method written in JAX. It runs inside XLA, so ``jax.vmap`` batches it
  and a GPU can run it; it takes a kept set-up (:func:`setup`: P's inverse, row norms,
  optionally the rows' Gram matrix), banded rows and a hot start.
- ``"proxsuite"`` (``solve_qp``'s default and the reference, :mod:`._proxsuite`) and any qpsolvers backend
  (:mod:`._qpsolvers`): on the host through ``jax.pure_callback`` with
  ``vmap_method="expand_dims"``, so a vmapped batch reaches **one** host call. A member
  that raises or returns non-finite values fails alone (``QPStatus.SOLVER_ERROR``).

Every backend is differentiable through the same ``jax.custom_vjp``: the backward pass
differentiates the KKT conditions at the solution, active set read off the multipliers,

.. math::

    \begin{bmatrix} P & A^\top & G_\mathcal{A}^\top \\ A & 0 & 0 \\ G_\mathcal{A} & 0 & 0\end{bmatrix}
    \begin{bmatrix} dx \\ dy \\ dz_\mathcal{A}\end{bmatrix} =
    -\begin{bmatrix} dP\,x + dq + dA^\top y + dG_\mathcal{A}^\top z_\mathcal{A} \\
    dA\,x - db \\ dG_\mathcal{A} x - d\beta_\mathcal{A}\end{bmatrix}

(``G`` stacks the rows ``C`` and the box, :math:`\beta` the active bound), solved in JAX.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc import _linalg
from jaxilc._checks import check_int
from jaxilc._qp import QP, QPSolution, ruiz_equilibrate, scale_solution, unscale_solution
from jaxilc._solver import _active_set, _interior_point, _proxsuite, _qpsolvers
from jaxilc._solver._active_set import Bands, Setup, WorkingSet, empty_working_set, setup, slots
from jaxilc._solver._status import Path, QPStatus

__all__ = ["Bands", "Path", "QPSolver", "QPStatus", "Setup", "WorkingSet", "as_solver", "empty_working_set",
           "setup", "slots", "solve_qp", "solve_qp_from"]

_XLA_BACKENDS = ("auto", "active_set", "interior_point")
_DEFAULT_TOL = dict.fromkeys(_XLA_BACKENDS, 1e-11)


@dataclasses.dataclass(frozen=True)
class QPSolver:
    """Settings of the QP solve (hashable; static under jit).

    Args:
        backend: ``"proxsuite"`` (default here) for ProxSuite's own dense API (the reference:
            warm start, native two-sided rows and box, ``solve_in_parallel`` for batches);
            one of the solvers inside XLA, exact to round-off and needing a positive
            definite Hessian: ``"active_set"`` (the dual active-set method, hot-started
            from the previous QP), ``"interior_point"`` (an interior-point crash start
            that finds the active set, then the active-set method from it) or ``"auto"``
            (the policy's default for the condensed form: the active-set method where the
            last QP's active set moved by at most ``switch`` rows, else the interior-point
            path; an active-set solve that overruns ``2·switch`` iterations or its slots is
            handed to the interior-point path); or any qpsolvers backend name
            (``"proxqp"``, ``"clarabel"``, ``"osqp"``, ...) for comparison.
        eps_abs, eps_rel: stopping tolerances. For ProxSuite and qpsolvers backends: on the
            residuals of the (scaled) problem, default ``eps_abs = 1e-12`` (at N = 314,
            1e-9 left a relative error of 3e-6 in Δu against Clarabel, 1e-12 leaves 2e-9).
            For ``"active_set"``: a row counts as violated beyond
            ``eps_abs·(‖x‖ + |bound|)`` on unit-norm rows, default 1e-11; ``eps_rel`` unused.
        max_iter: iteration limit; reaching it is reported as ``QPStatus.MAX_ITER``.
        warm_start: start from the previous iteration's multipliers. For ``"active_set"``
            (default on) the previous active set is the starting guess, pruned to a dual
            feasible one: the answer does not depend on it. For ProxSuite (default off;
            single box-free QPs only) it saved ~25% of the iterations on the tests'
            problems but left errors of 1e-9 m in u where a cold start gives 1e-13.
        scaling: Ruiz-equilibrate the QP in JAX before the solve (:func:`ruiz_equilibrate`,
            in :func:`solve_qp` itself; the solution is mapped back exactly). A kept set-up,
            bands or a working set need it off: they describe the QP as given.
            Default: on for the host backends (first-order and interior methods need it),
            off for ``"active_set"``, which normalises its rows itself and whose linear
            algebra does not depend on the column scaling.
        proxsuite_preconditioner: let ProxSuite run its own Ruiz preconditioner too. Off
            by default when ``scaling`` is on: the problem is already equilibrated and
            ProxSuite's C++ pass cost more than the solve itself (≈80 ms at N = 314).
        max_active: solvers inside XLA: slots of the hot-started active-set solve (default
            ``max(128, n/4)``, at most ``n``). By default a QP with more active rows is
            solved again on the interior-point path, with a slot for every row that can
            be active; with ``max_active`` given, it is reported as ``QPStatus.SOLVER_ERROR``.
        switch: ``"auto"`` only: how many rows may have entered or left the last QP's
            active set for the next QP to start on the active-set path (default
            ``max(16, n/8)``: where more move, an interior-point solve costs less than one
            active-set iteration per move).
        num_threads: threads for a batched ProxSuite solve (default: every core; XLA is
            idle while the callback runs).
        options: extra keyword arguments for a qpsolvers backend.
    """

    backend: str = "proxsuite"
    eps_abs: float | None = None
    eps_rel: float = 0.0
    max_iter: int = 10_000
    warm_start: bool | None = None
    scaling: bool | None = None
    proxsuite_preconditioner: bool | None = None
    max_active: int | None = None
    switch: int | None = None
    num_threads: int | None = None
    options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self):
        xla = self.backend in _XLA_BACKENDS
        if self.scaling is None:
            object.__setattr__(self, "scaling", not xla)
        if self.warm_start is None:
            object.__setattr__(self, "warm_start", xla)
        if self.proxsuite_preconditioner is None:
            object.__setattr__(self, "proxsuite_preconditioner", not self.scaling)
        if not xla and self.backend != "proxsuite":
            import qpsolvers

            if self.backend not in qpsolvers.available_solvers:
                raise ValueError(
                    f"solver backend {self.backend!r} is not available; choose one of "
                    f"{[*_XLA_BACKENDS, 'proxsuite']} or of qpsolvers' "
                    f"{sorted(qpsolvers.available_solvers)}"
                )
        eps = self.tolerance
        if not (eps >= 0 and self.eps_rel >= 0 and eps + self.eps_rel > 0):
            raise ValueError("solver eps_abs/eps_rel must be non-negative and not both zero")
        if self.max_active is not None:
            check_int(self.max_active, "solver max_active")
        if self.switch is not None:
            check_int(self.switch, "solver switch", minimum=0)
        if isinstance(self.max_iter, bool) or int(self.max_iter) < 1:
            raise ValueError(f"solver max_iter must be a positive int, got {self.max_iter}")

    @property
    def tolerance(self) -> float:
        """``eps_abs``, or the backend's default when it was not given."""
        return _DEFAULT_TOL.get(self.backend, 1e-12) if self.eps_abs is None else self.eps_abs

    @property
    def in_xla(self) -> bool:
        """Whether the backend runs inside XLA (no host callback)."""
        return self.backend in _XLA_BACKENDS


def as_solver(solver) -> QPSolver:
    """A :class:`QPSolver` from a ``QPSolver`` or a backend name."""
    if isinstance(solver, QPSolver):
        return solver
    if isinstance(solver, str):
        return QPSolver(backend=solver)
    raise ValueError(f"solver must be a backend name or a QPSolver, got {solver!r}")


# -- host backends -------------------------------------------------------------------------

_QP_NDIM = QP(2, 1, 2, 1, 2, 1, 1, 1, 1)
_SOL_NDIM = QPSolution(1, 1, 1, 1)


def _nan_like(warm: QPSolution) -> QPSolution:
    return QPSolution(*(np.full_like(a, np.nan) for a in warm))


def _host_solve(cfg: QPSolver, qp: QP, warm: QPSolution, active):
    """Solve every active problem of a (possibly batched, ``expand_dims``-style) stack."""
    qp = QP(*(np.asarray(a, dtype=np.float64) for a in qp))
    warm = QPSolution(*(np.asarray(a, dtype=np.float64) for a in warm))
    active = np.asarray(active)
    leads = [a.shape[: a.ndim - k] for a, k in zip((*qp, *warm), (*_QP_NDIM, *_SOL_NDIM))]
    batch = np.broadcast_shapes(*leads, active.shape)
    size = int(np.prod(batch, dtype=int))

    def flat(a, k):
        base = a.shape[a.ndim - k :]
        return np.broadcast_to(a, batch + base).reshape((size,) + base)

    qps = QP(*(flat(a, k) for a, k in zip(qp, _QP_NDIM)))
    warms = QPSolution(*(flat(a, k) for a, k in zip(warm, _SOL_NDIM)))
    wanted = np.broadcast_to(active, batch).reshape(size)
    todo = [i for i in range(size) if wanted[i]]
    problems = [QP(*(a[i] for a in qps)) for i in todo]
    guesses = [QPSolution(*(a[i] for a in warms)) for i in todo]
    solve = _proxsuite.solve if cfg.backend == "proxsuite" else _qpsolvers.solve
    results = [(QPSolution(*(np.zeros_like(a[0]) for a in warms)), QPStatus.SOLVED, 0)] * size
    try:
        solved = solve(problems, guesses, cfg)
    except Exception:  # noqa: BLE001  (one bad member must not kill the batch: retry alone)
        solved = []
        for p, g in zip(problems, guesses):
            try:
                solved.extend(solve([p], [g], cfg))
            except Exception:  # noqa: BLE001
                solved.append((_nan_like(g), QPStatus.SOLVER_ERROR, 0))
    for i, r in zip(todo, solved):
        results[i] = r
    stacked = QPSolution(
        *(
            np.stack([getattr(r[0], f) for r in results]).reshape(batch + getattr(warms, f).shape[1:])
            for f in QPSolution._fields
        )
    )
    status = np.array([int(r[1]) for r in results], dtype=np.int32).reshape(batch)
    iters = np.array([int(r[2]) for r in results], dtype=np.int32).reshape(batch)
    return stacked, status, iters


def _callback(cfg: QPSolver, qp: QP, warm: QPSolution, active):
    shapes = (
        QPSolution(*(jax.ShapeDtypeStruct(a.shape, jnp.float64) for a in warm)),
        jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.int32),
    )
    return jax.pure_callback(
        lambda q, w, a: _host_solve(cfg, q, w, a), shapes, qp, warm, active,
        vmap_method="expand_dims",
    )


def _xla_solve(cfg: QPSolver, bands, qp: QP, warm: QPSolution, kept, active, start, moved):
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
        k = slots(n, n_eq + m + n, cfg.max_active)
        empty = empty_working_set(k, None if kept.gram is not None else n, qp.q.dtype)
        working_set = empty if start is None else start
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


# -- differentiable solve ------------------------------------------------------------------


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _solve_diff(cfg: QPSolver, bands, qp: QP, warm: QPSolution, kept, active, start, moved):
    if cfg.in_xla:
        sol, status, iters, working_set, path = _xla_solve(cfg, bands, qp, warm, kept, active, start, moved)
    else:
        (sol, status, iters), working_set = _callback(cfg, qp, warm, active), start
        path = jnp.int32(Path.HOST)
    return sol, status.astype(jnp.float64), iters.astype(jnp.float64), working_set, path.astype(jnp.float64)


def _solve_fwd(cfg, bands, qp, warm, kept, active, start, moved):
    out = _solve_diff(cfg, bands, qp, warm, kept, active, start, moved)
    return out, (qp, out[0])


def _solve_bwd(cfg, bands, res, cot):
    qp, sol = res
    g = cot[0]
    n, n_eq, n_in = qp.q.shape[0], qp.b.shape[0], qp.l.shape[0]
    G = jnp.concatenate([qp.C, jnp.eye(n, dtype=qp.q.dtype)])
    z = jnp.concatenate([sol.z, sol.z_box])
    gz = jnp.concatenate([g.z, g.z_box])
    thresh = 1e-9 * jnp.maximum(1.0, jnp.max(jnp.abs(z), initial=0.0))
    act = jnp.abs(z) > thresh
    # only the active rows enter the adjoint system: the k largest multipliers, k the most
    # rows that can be active (independent rows, or the slots the user gave an XLA solver)
    k = slots(n, n_in + n, cfg.max_active) if cfg.in_xla and cfg.max_active else min(n, n_in + n)
    _, idx = jax.lax.top_k(jnp.where(act, jnp.abs(z), -1.0), k)
    used = act[idx]
    Ga = jnp.where(used[:, None], G[idx], 0.0)
    gza = jnp.where(used, gz[idx], 0.0)
    w = _adjoint_definite(qp.P, Ga, used, g.x, gza) if cfg.in_xla and n_eq == 0 else None
    if w is None:
        w = _adjoint_kkt(qp, Ga, used, g.x, g.y, gza)
    else:  # P only semi-definite (the proximal iterations solved it): the whole KKT system
        w = _linalg.where_needed(lambda w, *a: _adjoint_kkt(*a))(
            ~jnp.all(jnp.isfinite(w)), w, qp, Ga, used, g.x, g.y, gza)
    # more active rows than the system holds: the gradient is unknown, say so with NaN;
    # a zero cotangent (a rejected step) has a zero gradient, whatever the QP
    w = jnp.where(jnp.sum(act) > k, jnp.nan, w)
    w = jnp.where(jnp.any(g.x != 0) | jnp.any(g.y != 0) | jnp.any(gza != 0), w, 0.0)
    wx, wy = w[:n], w[n : n + n_eq]
    wz = jnp.zeros(n_in + n, w.dtype).at[idx].add(jnp.where(used, w[n + n_eq :], 0.0))
    x = sol.x
    gG = -(jnp.outer(z, wx) + jnp.outer(wz, x))
    upper = z > 0
    g_hi = jnp.where(act & upper, wz, 0.0)
    g_lo = jnp.where(act & ~upper, wz, 0.0)
    grad_qp = QP(
        P=-0.5 * (jnp.outer(wx, x) + jnp.outer(x, wx)),
        q=-wx,
        A=-(jnp.outer(sol.y, wx) + jnp.outer(wy, x)),
        b=wy,
        C=gG[:n_in],
        l=g_lo[:n_in],
        u=g_hi[:n_in],
        lb=g_lo[n_in:],
        ub=g_hi[n_in:],
    )
    # The kept is P's inverse: its influence is P's, already in grad_qp.P; the working set
    # only chooses the path to the same solution.
    return grad_qp, None, None, None, None, None


def _adjoint_kkt(qp: QP, Ga, used, gx, gy, gza):
    """The adjoint KKT system with the active rows ``Ga`` (zero rows on unused slots), by LU."""
    n_eq, k = qp.b.shape[0], Ga.shape[0]
    K = jnp.block(
        [
            [qp.P, qp.A.T, Ga.T],
            [qp.A, jnp.zeros((n_eq, n_eq)), jnp.zeros((n_eq, k))],
            [Ga, jnp.zeros((k, n_eq)), jnp.diag(jnp.where(used, 0.0, 1.0))],
        ]
    )
    return _linalg.solve(K, jnp.concatenate([gx, gy, gza]))


def _adjoint_definite(P, Ga, used, gx, gza):
    r"""The adjoint system without equalities for :math:`P \succ 0`, by its Schur
    complement: :math:`(G_a P^{-1} G_a^\top) w_z = G_a P^{-1} g_x - g_z`,
    :math:`w_x = P^{-1}(g_x - G_a^\top w_z)` (NaN where ``P`` has no Cholesky factor)."""
    L = _linalg.cholesky(P)
    Y = _linalg.solve_lower(L, Ga.T)
    S = Y.T @ Y + jnp.diag(jnp.where(used, 0.0, 1.0))
    wz = _linalg.cho_solve(_linalg.cholesky(S), Y.T @ _linalg.solve_lower(L, gx) - gza)
    wx = _linalg.cho_solve(L, gx - Ga.T @ wz)
    return jnp.concatenate([wx, wz])


_solve_diff.defvjp(_solve_fwd, _solve_bwd)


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
    sol, status, iters, working_set, path = _solve_diff(cfg, bands, qp, warm, kept, active, start, moved)
    if cfg.scaling:
        sol = unscale_solution(sol, scaling)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in sol]))
    status = status.astype(jnp.int32)
    ok = finite & (status != _active_set.SLOTS)  # more active rows than the slots the user gave
    status = jnp.where(ok, status, jnp.int32(QPStatus.SOLVER_ERROR))
    return sol, status, iters.astype(jnp.int32), working_set, path.astype(jnp.int32)
