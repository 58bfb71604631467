"""Host backend: any solver behind qpsolvers, for comparison."""

from __future__ import annotations

import numpy as np

from jaxilc._qp import QPSolution
from jaxilc._solver._status import QPStatus


def solve(problems, warms, cfg):
    """One ``qpsolvers.solve_problem`` per QP; two-sided rows and the box become one-sided
    rows with only the finite bounds. Returns ``(solution, status, iters)`` per problem."""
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
            problem, cfg.backend, initvals=warm.x if cfg.warm_start else None, **_options(cfg)
        )
        if not sol.found or sol.x is None:
            nan = QPSolution(*(np.full_like(a, np.nan) for a in warm))
            out.append((nan, QPStatus.SOLVER_ERROR, 0))
            continue
        z_all = np.zeros(n_in + n)
        zg = np.asarray(sol.z) if sol.z is not None else np.zeros(G.shape[0])
        z_all[up] += zg[: up.sum()]
        z_all[dn] -= zg[up.sum() :]
        y = np.asarray(sol.y) if sol.y is not None else np.zeros_like(qp.b)
        out.append((QPSolution(np.asarray(sol.x), y, z_all[:n_in], z_all[n_in:]), QPStatus.SOLVED, 0))
    return out


def _options(cfg) -> dict:
    tol = {
        "proxqp": {"eps_abs": cfg.tolerance, "eps_rel": cfg.eps_rel, "max_iter": cfg.max_iter},
        "osqp": {"eps_abs": cfg.tolerance, "eps_rel": cfg.eps_rel, "max_iter": cfg.max_iter},
        "clarabel": {
            "tol_gap_abs": cfg.tolerance,
            "tol_gap_rel": max(cfg.eps_rel, 1e-12),
            "tol_feas": cfg.tolerance,
            "max_iter": cfg.max_iter,
        },
    }.get(cfg.backend, {})
    return {**tol, **dict(cfg.options)}
