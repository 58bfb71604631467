r"""The SQP-ILC subproblem (qp-2) as fixed-shape arrays, in full and condensed form.

Standard form (ProxSuite's, two-sided rows and a box):

.. math::

    \min_x \tfrac12 x^\top P x + q^\top x \quad\text{s.t.}\quad
    A x = b,\quad l \le C x \le u,\quad lb \le x \le ub

with Lagrangian :math:`\tfrac12 x^\top P x + q^\top x + y^\top(Ax-b) + z^\top Cx + z_{box}^\top x`
(``z > 0`` where an upper bound is active). Absent constraints are zero-row arrays or
infinite bounds, never ``None``, so problems jit and vmap.

Full form (the paper's): :math:`x = (\Delta u, \Delta p)`, :math:`P = \mathrm{diag}(R, Q)`,
:math:`A = [-F,\ I]`, :math:`b = y_k - p_k`, input-limit rows on :math:`\Delta u`, the
workspace as a box on :math:`\Delta p`. The equality multiplier is the paper's
:math:`\lambda` of :math:`\mathcal L = J + \lambda^\top (p - f(u))`.

Condensed form: :math:`\Delta p = F\Delta u + r`, :math:`r = y_k - p_k` eliminated, so
:math:`P = R + F^\top Q F`, :math:`q = \nabla_u J + F^\top(Q r + \nabla_p J)` and the
workspace becomes rows :math:`F` with bounds :math:`\mathcal W - y_k`. Both forms give the
same :math:`(\Delta u, \Delta p, \lambda, \sigma)`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxilc import _window
from jaxilc._problem import TrackingProblem


class QP(NamedTuple):
    """``min ½xᵀPx + qᵀx  s.t.  Ax = b, l ≤ Cx ≤ u, lb ≤ x ≤ ub``."""

    P: jax.Array
    q: jax.Array
    A: jax.Array
    b: jax.Array
    C: jax.Array
    l: jax.Array
    u: jax.Array
    lb: jax.Array
    ub: jax.Array


class QPSolution(NamedTuple):
    """Primal ``x`` and multipliers of ``Ax = b`` (``y``), rows (``z``) and box (``z_box``)."""

    x: jax.Array
    y: jax.Array
    z: jax.Array
    z_box: jax.Array

    @classmethod
    def zeros_like(cls, qp: QP) -> QPSolution:
        return cls(jnp.zeros_like(qp.q), jnp.zeros_like(qp.b), jnp.zeros_like(qp.l), jnp.zeros_like(qp.q))


class Step(NamedTuple):
    r"""A QP solution in the policy's terms: :math:`\Delta u, \Delta p` ``(N, ·)`` and multipliers.

    ``lam`` ``(N·m,)`` belongs to :math:`\Delta p = F\Delta u + y - p`; ``sigma`` stacks the
    input-limit rows (v, a, j in order, each ``(N-n)·m_u``) and then the workspace rows
    ``(N·m,)`` if a workspace is set.
    """

    du: jax.Array
    dp: jax.Array
    lam: jax.Array
    sigma: jax.Array


def limit_rows(problem: TrackingProblem, u: jax.Array):
    """Input-limit rows ``G Δu`` with bounds ``±lim - G u``; zero rows when no limit is set."""
    N, m_u = u.shape
    blocks, lows, highs = [], [], []
    for order, lim in problem.limits():
        G = problem.difference_operator(order, m_u)
        bound = jnp.broadcast_to(lim, (N - order, m_u)).ravel()
        d = problem.difference(u, order).ravel()  # = G @ vec(u), in O(N)
        blocks.append(G)
        lows.append(-bound - d)
        highs.append(bound - d)
    if not blocks:
        empty = jnp.zeros((0,))
        return jnp.zeros((0, N * m_u)), empty, empty
    return jnp.concatenate(blocks), jnp.concatenate(lows), jnp.concatenate(highs)


def _workspace_bounds(problem: TrackingProblem, ref: jax.Array):
    """Workspace ``W - ref`` on flat outputs; ``None`` when no workspace is set."""
    if problem.workspace is None:
        return None
    shape = (problem.n_samples, problem.n_outputs)
    lower, upper = (jnp.broadcast_to(b, shape).ravel() for b in problem.workspace)
    return (lower - ref.ravel(), upper - ref.ravel())


def build_full(problem, u, p, y, F, R) -> QP:
    """The paper's QP (qp-2) over ``x = (Δu, Δp)``; ``F`` ``(N·m, N·m_u)``, ``R`` the u-Hessian."""
    g_u, g_p = problem.cost_gradient(u, p)
    _, Q = problem.cost_hessian(u.shape[1])
    n_u, n_p = F.shape[1], F.shape[0]
    P = jnp.block([[R, jnp.zeros((n_u, n_p))], [jnp.zeros((n_p, n_u)), Q]])
    G, lo, hi = limit_rows(problem, u)
    C = jnp.concatenate([G, jnp.zeros((G.shape[0], n_p))], axis=1)
    inf_u = jnp.full((n_u,), jnp.inf)
    ws = _workspace_bounds(problem, p)
    box_p = ws if ws is not None else (jnp.full((n_p,), -jnp.inf), jnp.full((n_p,), jnp.inf))
    return QP(
        P=P,
        q=jnp.concatenate([g_u.ravel(), g_p.ravel()]),
        A=jnp.concatenate([-F, jnp.eye(n_p)], axis=1),
        b=(y - p).ravel(),
        C=C,
        l=lo,
        u=hi,
        lb=jnp.concatenate([-inf_u, box_p[0]]),
        ub=jnp.concatenate([inf_u, box_p[1]]),
    )


def build_condensed(problem, u, p, y, F, R, output_rows=None, window: int | None = None) -> QP:
    """The QP over ``Δu`` alone, ``Δp = FΔu + (y - p)`` substituted. ``output_rows`` (an
    :class:`jaxilc._robust.OutputRows`) replaces the workspace rows ``F`` (bounds ``W - y``)
    and may add variables after ``Δu`` (the robust step's scale). ``window``: ``F`` is zero
    outside a causal window of that many samples (:mod:`jaxilc._window`)."""
    g_u, g_p = problem.cost_gradient(u, p)
    r = (y - p).ravel()
    P = R + _window.gram(F, problem.Qa, problem.n_samples, window)
    # q = g_u + F^T (g_p + Q^T r): products with vectors only (and no transposed copy of F)
    q = g_u.ravel() + (g_p.ravel() + _apply_output_weight(problem, r[:, None], transpose=True)[:, 0]) @ F
    G, lo, hi = limit_rows(problem, u)
    n_u = F.shape[1]
    free = jnp.full((n_u,), jnp.inf)
    lb, ub = -free, free
    if output_rows is not None:
        extra = output_rows.weight.shape[0]
        weight = jnp.diag(output_rows.weight * jnp.mean(jnp.diag(P)))
        P = jnp.block([[P, jnp.zeros((n_u, extra))], [jnp.zeros((extra, n_u)), weight]])
        q = jnp.concatenate([q, jnp.zeros((extra,))])
        G = jnp.concatenate([G, jnp.zeros((G.shape[0], extra))], axis=1)
        G, lo, hi = (jnp.concatenate(t) for t in ((G, output_rows.C), (lo, output_rows.lower),
                                                  (hi, output_rows.upper)))
        lb, ub = output_rows.box_lower, output_rows.box_upper
    elif (ws := _workspace_bounds(problem, y)) is not None:
        G, lo, hi = (jnp.concatenate(t) for t in ((G, F), (lo, ws[0]), (hi, ws[1])))
    return QP(
        P=P,
        q=q,
        A=jnp.zeros((0, P.shape[0])),
        b=jnp.zeros((0,)),
        C=G,
        l=lo,
        u=hi,
        lb=lb,
        ub=ub,
    )


def _apply_output_weight(problem, M, transpose=False):
    """``(2 I_N ⊗ Q_a) M`` (its transpose times ``M``) without forming the block-diagonal matrix."""
    return _window.weighted(problem.Qa.T if transpose else problem.Qa, M)


def step_from_full(problem, sol: QPSolution, n_u: int) -> Step:
    N = problem.n_samples
    du, dp = sol.x[:n_u], sol.x[n_u:]
    sigma = sol.z if problem.workspace is None else jnp.concatenate([sol.z, sol.z_box[n_u:]])
    return Step(du.reshape(N, -1), dp.reshape(N, -1), sol.y, sigma)


def step_from_condensed(problem, sol: QPSolution, u, p, y, F, output_blocks: int = 1) -> Step:
    r"""Recover :math:`\Delta p = F\Delta u + r` and :math:`\lambda = -(Q\Delta p + \nabla_p J + \sum_v \sigma_v)`,
    :math:`\sigma_v` the multipliers of the ``output_blocks`` blocks of output rows, the
    last rows (the workspace rows; for robust rows a block per vertex, or two: its upper
    and its lower row). Variables after ``Δu`` are dropped."""
    N = problem.n_samples
    du = sol.x[: F.shape[1]]
    dp = F @ du + (y - p).ravel()
    _, g_p = problem.cost_gradient(u, p)
    n_ws = 0 if problem.workspace is None else N * problem.n_outputs
    lam = -(_apply_output_weight(problem, dp[:, None])[:, 0] + g_p.ravel())
    if n_ws:
        blocks = sol.z[sol.z.shape[0] - n_ws * output_blocks :].reshape(output_blocks, n_ws)
        lam = lam - jnp.sum(blocks, axis=0)
    return Step(du.reshape(N, -1), dp.reshape(N, -1), lam, sol.z)


# -- scaling -------------------------------------------------------------------------------


class Scaling(NamedTuple):
    r"""``x = d ⊙ x̃``; rows of ``A`` times ``e``, rows of ``C`` times ``f``; cost times ``c``."""

    d: jax.Array
    e: jax.Array
    f: jax.Array
    c: jax.Array


def _inv_sqrt(norm):
    return jnp.where(norm > 0, 1.0 / jnp.sqrt(jnp.where(norm > 0, norm, 1.0)), 1.0)


def _scale_bound(bound, factor):
    """``factor * bound``, leaving infinite bounds infinite with a zero (not NaN) gradient."""
    finite = jnp.isfinite(bound)
    return jnp.where(finite, factor * jnp.where(finite, bound, 0.0), bound)


def ruiz_equilibrate(qp: QP, iterations: int = 5) -> tuple[QP, Scaling]:
    r"""Ruiz equilibration of the KKT matrix, then cost scaling (as OSQP does).

    Repeatedly divides each variable and each constraint row by the square root of the
    infinity norm of its column/row of :math:`\begin{bmatrix}P & A^\top & C^\top\\ A\\ C\end{bmatrix}`,
    so weights spanning 1e-2…1e6 and difference rows carrying :math:`1/dt^3` reach the solver
    as entries of order one. The solution of the scaled problem maps back exactly
    (:func:`unscale_solution`); only the solver's path changes.
    """

    absP, absA, absC = jnp.abs(qp.P), jnp.abs(qp.A), jnp.abs(qp.C)

    def colmax(M, rows):  # max_i |M_ij| rows_i, without forming the scaled matrix
        return jnp.max(M * rows[:, None], axis=0, initial=0.0)

    def rowmax(M, cols):
        return jnp.max(M * cols[None, :], axis=1, initial=0.0)

    def sweep(_, s):
        d, e, f = s
        col = d * jnp.maximum(jnp.maximum(colmax(absP, d), colmax(absA, e)), colmax(absC, f))
        return d * _inv_sqrt(col), e * _inv_sqrt(e * rowmax(absA, d)), f * _inv_sqrt(f * rowmax(absC, d))

    ones = lambda a: jnp.ones(a.shape[0], qp.q.dtype)
    d, e, f = jax.lax.fori_loop(0, iterations, sweep, (ones(qp.q), ones(qp.b), ones(qp.l)))
    Ps = d[:, None] * qp.P * d[None, :]
    qs = d * qp.q
    scale = jnp.maximum(jnp.mean(d * colmax(absP, d)), jnp.max(jnp.abs(qs), initial=0.0))
    c = jnp.clip(1.0 / jnp.where(scale > 0, scale, 1.0), 1e-8, 1e8)
    scaled = QP(
        P=c * Ps,
        q=c * qs,
        A=e[:, None] * qp.A * d[None, :],
        b=e * qp.b,
        C=f[:, None] * qp.C * d[None, :],
        l=_scale_bound(qp.l, f),
        u=_scale_bound(qp.u, f),
        lb=_scale_bound(qp.lb, 1.0 / d),
        ub=_scale_bound(qp.ub, 1.0 / d),
    )
    return scaled, Scaling(d, e, f, c)


def unscale_solution(sol: QPSolution, s: Scaling) -> QPSolution:
    r"""The solution of the QP that :func:`ruiz_equilibrate` scaled, back in the original
    variables and multipliers (:class:`Scaling` ``d, e, f, c``): :math:`x = d \odot \bar x`,
    :math:`y = e \odot \bar y / c`, :math:`z = f \odot \bar z / c`,
    :math:`z_{box} = \bar z_{box} / (c\, d)`."""
    return QPSolution(s.d * sol.x, s.e * sol.y / s.c, s.f * sol.z / s.c, sol.z_box / (s.c * s.d))


def scale_solution(sol: QPSolution, s: Scaling) -> QPSolution:
    return QPSolution(sol.x / s.d, s.c * sol.y / s.e, s.c * sol.z / s.f, s.c * s.d * sol.z_box)
