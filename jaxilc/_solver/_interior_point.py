r"""A primal-dual interior-point method inside XLA that finds a QP's active set for the
active-set method to finish (a crash start).

It solves :math:`\min \tfrac12 x^\top P x + q^\top x` over the banded difference rows and
the box of a :class:`~jaxilc.qp.QP` (rows normalised to :math:`\|c_i\| = 1`,
:math:`lo \le c_i^\top x \le hi`) by Mehrotra's predictor-corrector method. With slacks
:math:`s^\pm \ge 0` and multipliers :math:`z^\pm \ge 0` of the upper and lower bounds, each
iteration solves the Newton system

.. math::

    \Bigl(P + \rho I + \sum_i w_i c_i c_i^\top\Bigr)\, dx = r, \qquad
    w_i = z_i^+/s_i^+ + z_i^-/s_i^-,

whose matrix is :math:`P` plus a banded matrix (the rows are differences), factored once
by Cholesky and used for both the predictor and the corrector, for a fixed number of
iterations (fewer once the gap is closed). :func:`jaxilc.qp.solve_qp` runs it, under
``vmap``, member by member for the members that need it.

It does not return a solution: it returns the rows it found active (:math:`z_i > s_i`) with
their multipliers, from which :func:`jaxilc._solver._active_set.solve` starts and which it
corrects (rows that leave, rows the method did not see: equalities and dense rows such as
a workspace). The answer is the active-set method's, exact to round-off, whatever the
interior iterations left.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc import _linalg
from jaxilc._qp import QP

# Iterations of the interior-point method: on the case study's full-step QPs (hundreds of
# rows entering and leaving) 12 of them leave the active-set finish 0 rows to change, 11
# leave it 0-12 and 10 up to 22 (each costing about a fifth of an interior-point iteration)
ITERATIONS = 12
GAP = 1e-10  # relative complementarity gap at which the iterations stop early


def _band_atoms(bands, n: int):
    """Static column indices ``(m_b, U)`` and coefficients of the banded rows."""
    m_u, dt = bands.n_inputs, bands.dt
    N = bands.n_samples(n)
    U = max(bands.orders, default=0) + 1
    cols, coefs = [], []
    for order in bands.orders:
        w = np.array([(-1) ** (order - i) * math.comb(order, i) / dt**order if i <= order else 0.0
                      for i in range(U)])
        rows = np.arange((N - order) * m_u)
        c = ((rows // m_u)[:, None] + np.arange(U)[None, :]) * m_u + (rows % m_u)[:, None]
        cols.append(np.minimum(c, n - 1))
        coefs.append(np.broadcast_to(w, (rows.size, U)))
    if not cols:
        return np.zeros((0, U), np.int32), np.zeros((0, U))
    return np.concatenate(cols).astype(np.int32), np.concatenate(coefs)


def crash_start(qp: QP, kept, bands, iterations: int = ITERATIONS) -> tuple[jax.Array, jax.Array]:
    """Multipliers ``(n_eq + m + n,)`` over ``[A; C; I]`` (positive at an upper bound),
    nonzero on the banded and box rows that the interior-point iterations found active, and
    the number of iterations taken. ``kept``: the QP's :class:`~._rows.Setup` (row
    norms, proximal weight)."""
    n_eq, m, n = qp.A.shape[0], qp.C.shape[0], qp.q.shape[0]
    m_b = 0 if bands is None else bands.n_rows(n)
    cols, coefs = _band_atoms(bands, n) if m_b else (np.zeros((0, 1), np.int32), np.zeros((0, 1)))
    norms = jnp.concatenate([kept.norms[n_eq : n_eq + m_b], kept.norms[n_eq + m :]])
    coefs = jnp.asarray(coefs) / norms[:m_b, None]
    lo = jnp.concatenate([qp.l[:m_b], qp.lb]) / norms
    hi = jnp.concatenate([qp.u[:m_b], qp.ub]) / norms
    up, down = jnp.isfinite(hi), jnp.isfinite(lo)
    f_up, f_down = up.astype(qp.q.dtype), down.astype(qp.q.dtype)
    count = jnp.maximum(jnp.sum(f_up) + jnp.sum(f_down), 1.0)

    # units: x in the bounds' scale, the cost of order one
    bound_size = jnp.max(jnp.concatenate([jnp.where(up, jnp.abs(hi), 0.0), jnp.where(down, jnp.abs(lo), 0.0)]),
                         initial=0.0)
    sx = jnp.where(bound_size > 0, bound_size, 1.0)
    P = (jax.lax.stop_gradient(qp.P) + kept.rho * jnp.eye(n, dtype=qp.q.dtype)) * sx**2
    q = qp.q * sx
    cs = 1.0 / jnp.maximum(jnp.max(jnp.abs(jnp.diagonal(P))), jnp.max(jnp.abs(q), initial=0.0))
    P, q = P * cs, q * cs
    hi0, lo0 = jnp.where(up, hi / sx, 0.0), jnp.where(down, lo / sx, 0.0)

    ii = np.broadcast_to(cols[:, :, None], cols.shape + cols.shape[1:]).ravel()
    jj = np.broadcast_to(cols[:, None, :], cols.shape + cols.shape[1:]).ravel()
    pairs = (coefs[:, :, None] * coefs[:, None, :]).reshape(m_b, cols.shape[1] ** 2)

    def rows(x):
        banded = jnp.sum(x[cols] * coefs, axis=1) if m_b else jnp.zeros(0, x.dtype)
        return jnp.concatenate([banded, x])

    def rows_t(z):
        out = jnp.zeros(n, z.dtype).at[cols.ravel()].add((z[:m_b, None] * coefs).ravel()) if m_b else 0.0
        return out + z[m_b:]

    def factor(w):
        M = P + jnp.diag(w[m_b:])
        if m_b:
            M = M.at[ii, jj].add((w[:m_b, None] * pairs).ravel())
        return _linalg.cholesky(M)

    def residuals(x, su, sl, zu, zl):
        r = rows(x)
        return (P @ x + q + rows_t(f_up * zu - f_down * zl), f_up * (r + su - hi0), f_down * (sl - r + lo0))

    def direction(L, su, sl, zu, zl, rd, rpu, rpl, rcu, rcl):
        t = f_up * (zu * rpu - rcu) / su - f_down * (zl * rpl - rcl) / sl
        dx = _linalg.cho_solve(L, -rd - rows_t(t))
        r = rows(dx)
        dsu, dsl = -f_up * (rpu + r), f_down * (r - rpl)
        return dx, dsu, dsl, -f_up * (rcu + zu * dsu) / su, -f_down * (rcl + zl * dsl) / sl

    def longest(v, dv):
        return jnp.min(jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf), initial=jnp.inf)

    def step_length(su, sl, zu, zl, d):
        _, dsu, dsl, dzu, dzl = d
        return jnp.min(jnp.stack([longest(su, dsu), longest(sl, dsl), longest(zu, dzu), longest(zl, dzl), 1.0]))

    def gap(su, sl, zu, zl):
        return (jnp.sum(f_up * su * zu) + jnp.sum(f_down * sl * zl)) / count

    # start: the least-squares point of the cost and the rows' bounds, slacks shifted inside
    L = factor(f_up + f_down)
    x = _linalg.cho_solve(L, -q + rows_t(f_up * hi0 + f_down * lo0))
    r = rows(x)
    su, sl = jnp.where(up, hi0 - r, 1.0), jnp.where(down, r - lo0, 1.0)
    low = jnp.minimum(jnp.min(jnp.where(up, su, jnp.inf)), jnp.min(jnp.where(down, sl, jnp.inf)))
    shift = jnp.where(low < 1.0, 1.0 - low, 0.0)
    su, sl = jnp.where(up, su + shift, 1.0), jnp.where(down, sl + shift, 1.0)
    zu, zl = f_up, f_down

    def body(c):
        x, su, sl, zu, zl, it, _ = c
        rd, rpu, rpl = residuals(x, su, sl, zu, zl)
        mu = gap(su, sl, zu, zl)
        L = factor(f_up * zu / su + f_down * zl / sl)
        aff = direction(L, su, sl, zu, zl, rd, rpu, rpl, f_up * su * zu, f_down * sl * zl)
        a = step_length(su, sl, zu, zl, aff)
        _, dsu, dsl, dzu, dzl = aff
        mu_aff = gap(su + a * dsu, sl + a * dsl, zu + a * dzu, zl + a * dzl)
        sigma = (mu_aff / jnp.where(mu > 0, mu, 1.0)) ** 3
        rcu = f_up * (su * zu + dsu * dzu - sigma * mu)
        rcl = f_down * (sl * zl + dsl * dzl - sigma * mu)
        d = direction(L, su, sl, zu, zl, rd, rpu, rpl, rcu, rcl)
        a = 0.99 * step_length(su, sl, zu, zl, d)
        dx, dsu, dsl, dzu, dzl = d
        x, zu, zl = x + a * dx, zu + a * dzu, zl + a * dzl
        su, sl = jnp.where(up, su + a * dsu, 1.0), jnp.where(down, sl + a * dsl, 1.0)
        objective = jnp.abs(0.5 * x @ (P @ x) + q @ x)
        done = gap(su, sl, zu, zl) * count <= GAP * jnp.maximum(objective, 1e-300)
        return x, su, sl, zu, zl, it + 1, done | ~jnp.all(jnp.isfinite(x))

    init = (x, su, sl, zu, zl, jnp.int32(0), jnp.asarray(False))
    _, su, sl, zu, zl, taken, _ = jax.lax.while_loop(lambda c: ~c[-1] & (c[-2] < iterations), body, init)
    z = jnp.where(zu > su, zu, 0.0) - jnp.where(zl > sl, zl, 0.0)
    z = jnp.where(jnp.isfinite(z), z, 0.0)
    zeros = jnp.zeros(n_eq, z.dtype), jnp.zeros(m - m_b, z.dtype)
    return jnp.concatenate([zeros[0], z[:m_b], zeros[1], z[m_b:]]), taken
