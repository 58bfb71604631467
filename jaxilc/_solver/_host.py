"""The host backends (ProxSuite, qpsolvers) from jitted code: one ``jax.pure_callback`` for
a whole vmapped batch, each member solved (and failing) alone. They keep no state."""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._qp import QP, QPSolution
from jaxilc._solver._backend import Backend
from jaxilc._solver._status import Path, QPStatus

_QP_NDIM = QP(2, 1, 2, 1, 2, 1, 1, 1, 1)
_SOL_NDIM = QPSolution(1, 1, 1, 1)


class HostBackend(Backend):
    """A solver on the host: the module ``method``'s ``solve(problems, warms, cfg)`` returns
    ``(solution, status, iterations)`` for each numpy :class:`QP` of a list."""

    in_xla = False

    def __init__(self, method: types.ModuleType):
        self.method = method

    def init(self, cfg, qp, bands):
        return None

    def solve(self, cfg, bands, qp, warm, state, active):
        sol, status, iters = jax.pure_callback(
            lambda q, w, a: _host_solve(self.method.solve, cfg, q, w, a), _shapes(warm), qp, warm, active,
            vmap_method="expand_dims",
        )
        return sol, status, iters, state, jnp.int32(Path.HOST)


def _shapes(warm: QPSolution):
    return (QPSolution(*(jax.ShapeDtypeStruct(a.shape, jnp.float64) for a in warm)),
            jax.ShapeDtypeStruct((), jnp.int32), jax.ShapeDtypeStruct((), jnp.int32))


def _nan_like(warm: QPSolution) -> QPSolution:
    return QPSolution(*(np.full_like(a, np.nan) for a in warm))


def _host_solve(method, cfg, qp: QP, warm: QPSolution, active):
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
    results = [(QPSolution(*(np.zeros_like(a[0]) for a in warms)), QPStatus.SOLVED, 0)] * size
    try:
        solved = method(problems, guesses, cfg)
    except Exception:  # noqa: BLE001  (one bad member must not kill the batch: retry alone)
        solved = []
        for p, g in zip(problems, guesses):
            try:
                solved.extend(method([p], [g], cfg))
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
