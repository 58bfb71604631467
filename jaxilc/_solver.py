r"""Dense QP solves from jitted JAX code: ProxSuite (native or through qpsolvers).

:func:`solve_qp` calls the solver on the host with ``jax.pure_callback`` and
``vmap_method="expand_dims"``: under ``jax.vmap`` the callback receives the whole batch and
hands it to **one** solver call (``proxsuite.proxqp.dense.solve_in_parallel`` for the native
backend). It is differentiable with ``jax.custom_vjp``: the backward pass differentiates the
KKT conditions at the solution, with the active set read off the multipliers,

.. math::

    \begin{bmatrix} P & A^\top & G_\mathcal{A}^\top \\ A & 0 & 0 \\ G_\mathcal{A} & 0 & 0\end{bmatrix}
    \begin{bmatrix} dx \\ dy \\ dz_\mathcal{A}\end{bmatrix} =
    -\begin{bmatrix} dP\,x + dq + dA^\top y + dG_\mathcal{A}^\top z_\mathcal{A} \\
    dA\,x - db \\ dG_\mathcal{A} x - d\beta_\mathcal{A}\end{bmatrix}

(``G`` stacks the rows ``C`` and the box, :math:`\beta` the active bound), solved in JAX.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._qp import QP, QPSolution


class Status(enum.IntEnum):
    """Per-iteration status codes reported by the policy and by :func:`jaxilc.run`."""

    SOLVED = 0  #: QP solved, step taken
    MAX_ITER = 1  #: QP solver hit its iteration limit; step rejected
    PRIMAL_INFEASIBLE = 2  #: QP infeasible (e.g. workspace unreachable); step rejected
    DUAL_INFEASIBLE = 3  #: QP unbounded; step rejected
    SOLVER_ERROR = 4  #: solver failed otherwise or returned non-finite values; step rejected
    BAD_MEASUREMENT = 5  #: measurement had NaN/inf (failed experiment); step rejected
    CONVERGED = 6  #: ``||Δz*|| < tol`` reached earlier; state frozen, no step


@dataclasses.dataclass(frozen=True)
class QPSolver:
    """Settings of the QP solve (hashable; static under jit).

    Args:
        backend: ``"proxsuite"`` for ProxSuite's own dense API (warm start, native
            two-sided rows and box, ``solve_in_parallel`` for batches), or any qpsolvers
            backend name (``"proxqp"``, ``"clarabel"``, ``"osqp"``, ...) for comparison.
        eps_abs, eps_rel: stopping tolerances on the residuals of the (scaled) problem. They
            bound residuals, not the error in ``x``: at N = 314, 1e-9 left a relative
            error of 3e-6 in Δu (against Clarabel at 1e-12), 1e-12 leaves 2e-9 for about
            20% more time, hence the default.
        max_iter: iteration limit; reaching it is reported as ``Status.MAX_ITER``.
        warm_start: start ProxSuite from the previous iteration's multipliers (single
            QPs without a box). Off by default: on the tests' problems it saved ~25% of
            the iterations but left errors of 1e-9 m in u where a cold start gives 1e-13;
            at N = 314 it saved 5% of the time (see docs/engine.md).
        scaling: Ruiz-equilibrate the QP in JAX before the solve (:func:`ruiz_equilibrate`).
        proxsuite_preconditioner: let ProxSuite run its own Ruiz preconditioner too. Off
            by default when ``scaling`` is on: the problem is already equilibrated and
            ProxSuite's C++ pass cost more than the solve itself (≈80 ms at N = 314).
        num_threads: threads for a batched ProxSuite solve (default: every core; XLA is
            idle while the callback runs).
        options: extra keyword arguments for a qpsolvers backend.
    """

    backend: str = "proxsuite"
    eps_abs: float = 1e-12
    eps_rel: float = 0.0
    max_iter: int = 10_000
    warm_start: bool = False
    scaling: bool = True
    proxsuite_preconditioner: bool | None = None
    num_threads: int | None = None
    options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self):
        if self.proxsuite_preconditioner is None:
            object.__setattr__(self, "proxsuite_preconditioner", not self.scaling)
        if self.backend != "proxsuite":
            import qpsolvers

            if self.backend not in qpsolvers.available_solvers:
                raise ValueError(
                    f"solver backend {self.backend!r} is not available; choose 'proxsuite' or "
                    f"one of qpsolvers' {sorted(qpsolvers.available_solvers)}"
                )
        if not (self.eps_abs >= 0 and self.eps_rel >= 0 and self.eps_abs + self.eps_rel > 0):
            raise ValueError("solver eps_abs/eps_rel must be non-negative and not both zero")
        if int(self.max_iter) < 1:
            raise ValueError(f"solver max_iter must be positive, got {self.max_iter}")


def as_solver(solver) -> QPSolver:
    """A :class:`QPSolver` from a ``QPSolver`` or a backend name."""
    if isinstance(solver, QPSolver):
        return solver
    if isinstance(solver, str):
        return QPSolver(backend=solver)
    raise ValueError(f"solver must be a backend name or a QPSolver, got {solver!r}")


# -- host side -----------------------------------------------------------------------------

_BIG = 1e20  # what an infinite bound becomes for ProxSuite
_QP_NDIM = QP(2, 1, 2, 1, 2, 1, 1, 1, 1)
_SOL_NDIM = QPSolution(1, 1, 1, 1)


def _proxsuite_status(status) -> Status:
    import proxsuite

    out = proxsuite.proxqp.QPSolverOutput
    return {
        out.PROXQP_SOLVED: Status.SOLVED,
        out.PROXQP_MAX_ITER_REACHED: Status.MAX_ITER,
        out.PROXQP_PRIMAL_INFEASIBLE: Status.PRIMAL_INFEASIBLE,
        out.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: Status.PRIMAL_INFEASIBLE,
        out.PROXQP_DUAL_INFEASIBLE: Status.DUAL_INFEASIBLE,
    }.get(status, Status.SOLVER_ERROR)


def _solve_proxsuite(problems, warms, cfg: QPSolver):
    """ProxSuite's dense API. One QP: ``solve()``, warm-started if asked (and box-free).
    A box-free batch: one ``BatchQP`` built in place and one ``solve_in_parallel`` call
    (which takes no initial guess: a batch starts cold). A batch with a box: one by one,
    since ``BatchQP`` builds box-free QPs and copying QPs into a ``VectorQP`` cost more
    than solving them (≈0.2 s per QP at N = 314)."""
    import proxsuite

    dense = proxsuite.proxqp.dense
    boxes = [bool(np.isfinite(qp.lb).any() or np.isfinite(qp.ub).any()) for qp in problems]
    batched = len(problems) > 1 and not any(boxes)
    batch = dense.BatchQP(len(problems)) if batched else None
    handles = []
    for qp, has_box in zip(problems, boxes):
        n, n_eq, n_in = qp.q.shape[0], qp.b.shape[0], qp.l.shape[0]
        h = batch.init_qp_in_place(n, n_eq, n_in) if batched else dense.QP(n, n_eq, n_in, has_box)
        h.settings.eps_abs = cfg.eps_abs
        h.settings.eps_rel = cfg.eps_rel
        h.settings.max_iter = cfg.max_iter
        h.settings.verbose = False
        # ProxSuite accepts inf bounds but runs several times slower with them.
        l, u, lb, ub = (np.clip(a, -_BIG, _BIG) for a in (qp.l, qp.u, qp.lb, qp.ub))
        h.init(
            qp.P, qp.q, qp.A, qp.b, qp.C, l, u, *((lb, ub) if has_box else ()),
            compute_preconditioner=cfg.proxsuite_preconditioner,
        )
        handles.append(h)
    if batched:
        dense.solve_in_parallel(batch, num_threads=cfg.num_threads or os.cpu_count())
    else:
        for h, warm, has_box in zip(handles, warms, boxes):
            if cfg.warm_start and not has_box and len(handles) == 1:
                # ProxSuite 0.8's warm start takes no box multipliers and misbehaves with a
                # box (empty or infeasible results), so a boxed QP always starts cold.
                h.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
                h.solve(warm.x, warm.y, warm.z)
            else:
                h.solve()
    out = []
    for h, warm, has_box in zip(handles, warms, boxes):
        r = h.results
        n_in = warm.z.shape[0]
        z = np.asarray(r.z)
        z_box = z[n_in:] if has_box else np.zeros_like(warm.x)
        sol = QPSolution(np.array(r.x), np.array(r.y), z[:n_in].copy(), z_box.copy())
        out.append((sol, _proxsuite_status(r.info.status), r.info.iter))
    return out


def _solve_qpsolvers(problems, warms, cfg: QPSolver):
    import qpsolvers

    out = []
    for qp, warm in zip(problems, warms):
        n, n_in = qp.q.shape[0], qp.l.shape[0]
        rows = np.concatenate([qp.C, np.eye(n)])
        lo, hi = np.concatenate([qp.l, qp.lb]), np.concatenate([qp.u, qp.ub])
        up, dn = np.isfinite(hi), np.isfinite(lo)
        G = np.concatenate([rows[up], -rows[dn]])
        h = np.concatenate([hi[up], -lo[dn]])
        problem = qpsolvers.Problem(
            qp.P,
            qp.q,
            G if G.shape[0] else None,
            h if G.shape[0] else None,
            qp.A if qp.A.shape[0] else None,
            qp.b if qp.A.shape[0] else None,
        )
        sol = qpsolvers.solve_problem(
            problem,
            cfg.backend,
            initvals=warm.x if cfg.warm_start else None,
            **_qpsolvers_options(cfg),
        )
        if not sol.found or sol.x is None:
            nan = QPSolution(*(np.full_like(a, np.nan) for a in warm))
            out.append((nan, Status.SOLVER_ERROR, 0))
            continue
        z_all = np.zeros(n_in + n)
        zg = np.asarray(sol.z) if sol.z is not None else np.zeros(G.shape[0])
        z_all[up] += zg[: up.sum()]
        z_all[dn] -= zg[up.sum() :]
        y = np.asarray(sol.y) if sol.y is not None else np.zeros_like(qp.b)
        out.append((QPSolution(np.asarray(sol.x), y, z_all[:n_in], z_all[n_in:]), Status.SOLVED, 0))
    return out


def _qpsolvers_options(cfg: QPSolver) -> dict:
    tol = {
        "proxqp": {"eps_abs": cfg.eps_abs, "eps_rel": cfg.eps_rel, "max_iter": cfg.max_iter},
        "osqp": {"eps_abs": cfg.eps_abs, "eps_rel": cfg.eps_rel, "max_iter": cfg.max_iter},
        "clarabel": {
            "tol_gap_abs": cfg.eps_abs,
            "tol_gap_rel": max(cfg.eps_rel, 1e-12),
            "tol_feas": cfg.eps_abs,
            "max_iter": cfg.max_iter,
        },
    }.get(cfg.backend, {})
    return {**tol, **dict(cfg.options)}


def _host_solve(cfg: QPSolver, qp: QP, warm: QPSolution):
    """Solve every problem of a (possibly batched, ``expand_dims``-style) stack of QPs."""
    qp = QP(*(np.asarray(a, dtype=np.float64) for a in qp))
    warm = QPSolution(*(np.asarray(a, dtype=np.float64) for a in warm))
    leads = [a.shape[: a.ndim - k] for a, k in zip((*qp, *warm), (*_QP_NDIM, *_SOL_NDIM))]
    batch = np.broadcast_shapes(*leads)
    size = int(np.prod(batch, dtype=int))

    def flat(a, k):
        base = a.shape[a.ndim - k :]
        return np.broadcast_to(a, batch + base).reshape((size,) + base)

    qps = QP(*(flat(a, k) for a, k in zip(qp, _QP_NDIM)))
    warms = QPSolution(*(flat(a, k) for a, k in zip(warm, _SOL_NDIM)))
    problems = [QP(*(a[i] for a in qps)) for i in range(size)]
    guesses = [QPSolution(*(a[i] for a in warms)) for i in range(size)]
    solve = _solve_proxsuite if cfg.backend == "proxsuite" else _solve_qpsolvers
    results = solve(problems, guesses, cfg)
    sols = [r[0] for r in results]
    stacked = QPSolution(
        *(
            np.stack([getattr(s, f) for s in sols]).reshape(batch + getattr(warms, f).shape[1:])
            for f in QPSolution._fields
        )
    )
    status = np.array([int(r[1]) for r in results], dtype=np.int32).reshape(batch)
    iters = np.array([int(r[2]) for r in results], dtype=np.int32).reshape(batch)
    return stacked, status, iters


def _callback(cfg: QPSolver, qp: QP, warm: QPSolution):
    shapes = (
        QPSolution(*(jax.ShapeDtypeStruct(a.shape, jnp.float64) for a in warm)),
        jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.int32),
    )
    return jax.pure_callback(
        lambda q, w: _host_solve(cfg, q, w), shapes, qp, warm, vmap_method="expand_dims"
    )


# -- differentiable solve ------------------------------------------------------------------


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _solve_diff(cfg: QPSolver, qp: QP, warm: QPSolution):
    sol, status, iters = _callback(cfg, qp, warm)
    return sol, status.astype(jnp.float64), iters.astype(jnp.float64)


def _solve_fwd(cfg, qp, warm):
    out = _solve_diff(cfg, qp, warm)
    return out, (qp, out[0])


def _solve_bwd(cfg, res, cot):
    qp, sol = res
    g = cot[0]
    n, n_eq, n_in = qp.q.shape[0], qp.b.shape[0], qp.l.shape[0]
    G = jnp.concatenate([qp.C, jnp.eye(n, dtype=qp.q.dtype)])
    z = jnp.concatenate([sol.z, sol.z_box])
    gz = jnp.concatenate([g.z, g.z_box])
    thresh = 1e-9 * jnp.maximum(1.0, jnp.max(jnp.abs(z), initial=0.0))
    act = jnp.abs(z) > thresh
    Ga = jnp.where(act[:, None], G, 0.0)
    K = jnp.block(
        [
            [qp.P, qp.A.T, Ga.T],
            [qp.A, jnp.zeros((n_eq, n_eq)), jnp.zeros((n_eq, n_in + n))],
            [Ga, jnp.zeros((n_in + n, n_eq)), jnp.diag(jnp.where(act, 0.0, 1.0))],
        ]
    )
    rhs = jnp.concatenate([g.x, g.y, jnp.where(act, gz, 0.0)])
    w = jnp.linalg.solve(K, rhs)
    wx, wy, wz = w[:n], w[n : n + n_eq], w[n + n_eq :]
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
    return grad_qp, jax.tree_util.tree_map(jnp.zeros_like, sol)


_solve_diff.defvjp(_solve_fwd, _solve_bwd)


def solve_qp(qp: QP, solver: QPSolver | str = "proxsuite", warm: QPSolution | None = None):
    """Solve ``qp`` (a :class:`QP` of arrays, maybe vmapped) on the host.

    Returns ``(solution, status, iterations)``: a :class:`QPSolution`, a :class:`Status`
    code (int32) and the solver's iteration count. Differentiable (see module docstring);
    ``warm`` is a starting guess and carries no gradient. A failed solve is reported in
    ``status``; its solution must not be used as a step.
    """
    cfg = as_solver(solver)
    if warm is None:
        warm = QPSolution.zeros_like(qp)
    warm = jax.lax.stop_gradient(warm)
    sol, status, iters = _solve_diff(cfg, qp, warm)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in sol]))
    status = jnp.where(finite, status.astype(jnp.int32), jnp.int32(Status.SOLVER_ERROR))
    return sol, status, iters.astype(jnp.int32)
