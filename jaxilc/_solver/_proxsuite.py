"""Host backend: ProxSuite's dense API (the reference backend)."""

from __future__ import annotations

import os

import numpy as np

from jaxilc._qp import QPSolution
from jaxilc._solver._status import QPStatus

_BIG = 1e20  # what an infinite bound becomes for ProxSuite


def _status(status) -> QPStatus:
    import proxsuite

    out = proxsuite.proxqp.QPSolverOutput
    return {
        out.PROXQP_SOLVED: QPStatus.SOLVED,
        out.PROXQP_MAX_ITER_REACHED: QPStatus.MAX_ITER,
        out.PROXQP_PRIMAL_INFEASIBLE: QPStatus.PRIMAL_INFEASIBLE,
        out.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: QPStatus.PRIMAL_INFEASIBLE,
        out.PROXQP_DUAL_INFEASIBLE: QPStatus.DUAL_INFEASIBLE,
    }.get(status, QPStatus.SOLVER_ERROR)


def solve(problems, warms, cfg):
    """ProxSuite's dense API. One QP: ``solve()``, warm-started if asked (and box-free).
    A box-free batch: one ``BatchQP`` built in place and one ``solve_in_parallel`` call
    (which takes no initial guess: a batch starts cold). A batch with a box: one by one,
    since ``BatchQP`` builds box-free QPs and copying QPs into a ``VectorQP`` costs more
    than solving them. Returns ``(solution, status, iters)``
    per problem."""
    import proxsuite

    dense = proxsuite.proxqp.dense
    boxes = [bool(np.isfinite(qp.lb).any() or np.isfinite(qp.ub).any()) for qp in problems]
    batched = len(problems) > 1 and not any(boxes)
    batch = dense.BatchQP(len(problems)) if batched else None
    handles = []
    for qp, has_box in zip(problems, boxes):
        n, n_eq, n_in = qp.q.shape[0], qp.b.shape[0], qp.l.shape[0]
        h = batch.init_qp_in_place(n, n_eq, n_in) if batched else dense.QP(n, n_eq, n_in, has_box)
        h.settings.eps_abs = cfg.tolerance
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
        out.append((sol, _status(r.info.status), r.info.iter))
    return out
