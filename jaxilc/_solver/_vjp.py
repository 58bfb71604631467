"""One differentiable solve for every backend: a ``jax.custom_vjp`` whose backward pass
differentiates the KKT conditions at the solution (see :mod:`jaxilc._solver`)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxilc import _linalg, _trees
from jaxilc._qp import QP, QPSolution
from jaxilc._solver._active_set import slots
from jaxilc._solver._config import QPSolver


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def solve_diff(cfg: QPSolver, bands, qp: QP, warm: QPSolution, state, active):
    sol, status, iters, new, path = cfg.method.solve(cfg, bands, qp, warm, state, active)
    new = _trees.changed(new, state)  # what the state kept for the run is not copied out
    return sol, status.astype(jnp.float64), iters.astype(jnp.float64), new, path.astype(jnp.float64)


def _solve_fwd(cfg, bands, qp, warm, state, active):
    out = solve_diff(cfg, bands, qp, warm, state, active)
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
    # The backend's state (P's factor, the last working set) only chooses the path to the
    # same solution: P's influence is in grad_qp.P.
    return grad_qp, None, None, None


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


solve_diff.defvjp(_solve_fwd, _solve_bwd)
