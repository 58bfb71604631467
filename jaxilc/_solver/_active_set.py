r"""A dual active-set QP solver (Goldfarb–Idnani) that runs inside XLA.

For :math:`\min \tfrac12 x^\top P x + q^\top x` with :math:`P \succ 0` and rows
:math:`lo \le c_i^\top x \le hi` (the equalities, the two-sided rows and the box of a
:class:`~jaxilc.qp.QP`, each row normalised to :math:`\|c_i\| = 1`). With
:math:`H = P^{-1}` and an active set :math:`\mathcal A` of signed normals
:math:`n_j = s_j c_{i_j}` (bounds :math:`\beta_j`), the minimiser over
:math:`N_\mathcal A^\top x = \beta_\mathcal A` is

.. math::

    x = x_0 - Y\mu, \quad x_0 = -Hq,\quad Y = H N_\mathcal A,\quad
    S\mu = N_\mathcal A^\top x_0 - \beta_\mathcal A,\quad S = N_\mathcal A^\top H N_\mathcal A,

and :math:`(x, \mu \ge 0)` is dual feasible. Each iteration takes the most violated row
:math:`p` (violation :math:`v`), moves along :math:`dx = H(n_p - N_\mathcal A r)`,
:math:`r = S^{-1} N_\mathcal A^\top H n_p`, by :math:`t = \min(v/n_p^\top dx,\ \min_{r_j > 0}
\mu_j / r_j)`: a full step adds :math:`p`, a partial one drops the blocking row. The dual
objective rises monotonically; the loop ends when no row is violated (optimal), when a
violated row cannot be reached (primal infeasible) or at ``max_iter``.

What makes it cheap for ILC:

- The set-up is an input (:func:`setup`): for a linear model it is computed once per run
  and holds :math:`H = P^{-1}` (and the rows' Gram matrix), for a changing Jacobian it is
  computed once per QP and holds only the Cholesky factor of :math:`P`. An iteration then
  costs one solve with :math:`P` (a product with a kept :math:`H`), one product with the
  rows and :math:`O(k^2)` work on the Cholesky factor of the small :math:`S` (the active
  set lives in ``k`` fixed slots, the used ones leading): a joining row borders it, a
  leaving one is deleted by a rank-one update (no downdate). (Updating an explicit
  :math:`S^{-1}` by bordering and downdating drifted into wrong decisions when :math:`H` is
  ill-conditioned, e.g. in the proximal iterations below.) With a kept :math:`H` the loop
  holds no ``(k, n)`` array: under ``vmap`` a batch shares each product with :math:`H`.
- The leading rows may be declared banded difference operators (:class:`Bands`): their
  products cost :math:`O(n)`, not :math:`O(n\cdot m)`.
- Without a Gram matrix (a per-QP set-up, or a basis too large for it), large dense rows
  (a long trial's workspace, beyond ``DEFER_DENSE`` entries) are looked at only when no
  other row is violated (any violated row may enter: the dual objective rises all the
  same), and with a kept :math:`H` a row
  made of unit vectors (a banded row, the box) gets :math:`H n_p` from a few rows of
  :math:`H`: most of its iterations then read no :math:`n \times n` array, only the
  slots' :math:`Y`.
- Hot start: the previous QP's :class:`WorkingSet` (same ``P`` and rows: the factor is
  reused as is) or else its multipliers give the first active set; rows whose multiplier
  is negative in the new QP are dropped, all at once (the survivors' factor computed
  afresh), until the start is dual feasible.
- The active set lives in ``max_active`` slots (default ``max(128, n/4)``, never more
  than ``n``): a QP whose active set outgrows them stops with the code ``SLOTS``, never
  with a wrong answer; :func:`jaxilc.qp.solve_qp` then solves it again from the
  interior-point crash start with a slot for every row that can be active.

The final active set is re-solved once and refined with one Newton step on the KKT
system with :math:`P` itself, so the answer does not carry the inverse's round-off.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxilc import _linalg
from jaxilc._qp import QP
from jaxilc._solver._rows import (
    Bands,
    Rows,
    Setup,
    gram_column,
    setup,
    solve_leading,
    solve_rows,
)
from jaxilc._solver._slot_factor import (
    drop_slot,
    factor,
    forward_back,
    keep_slots,
    moved_where,
    schur_solve,
    well_conditioned,
)
from jaxilc._solver._status import QPStatus

__all__ = ["Bands", "Setup", "WorkingSet", "empty_working_set", "setup", "slots", "solve"]

# Codes returned by :func:`solve`: the QPStatus codes, and SLOTS, its own: the active set
# outgrew the slots (the caller hands the QP on to a solve with more of them).
SOLVED, MAX_ITER, INFEASIBLE, ERROR = (int(s) for s in (QPStatus.SOLVED, QPStatus.MAX_ITER, QPStatus.PRIMAL_INFEASIBLE,
                                                         QPStatus.SOLVER_ERROR))
SLOTS = 8
assert SLOTS not in set(QPStatus)

# entries of the dense rows (32 MB) above which an iteration looks at them only when no
# other row is violated; smaller ones (the letter's 628 × 628) are looked at every iteration
DEFER_DENSE = 2**22


class _State(NamedTuple):
    x: jax.Array  # (n,) primal iterate
    idx: jax.Array  # (k,) row in each slot, -1 when free
    side: jax.Array  # (k,) +1 upper / -1 lower bound active
    mu: jax.Array  # (k,) multipliers >= 0 of the signed normals
    s_diag: jax.Array  # (k,) diagonal of S = NA H NA^T (NA: the signed normalised normals of the slots)
    Y: jax.Array | None  # (k, n) NA H, kept only without a shared H (see WorkingSet)
    L: jax.Array  # (k, k) Cholesky factor of S on the used slots (identity elsewhere)
    in_set: jax.Array  # (m_total,) bool: row is active
    pend: jax.Array  # () row being added, -1 if none
    pend_side: jax.Array
    mu_p: jax.Array
    y_p: jax.Array  # (n,) H n_p
    col_p: jax.Array  # (k,) NA H n_p
    d_p: jax.Array  # () n_p^T H n_p
    it: jax.Array
    code: jax.Array  # SOLVED / MAX_ITER / INFEASIBLE / ERROR, valid once done
    done: jax.Array
    full: jax.Array  # the active set outgrew the slots


def slots(n: int, m_total: int, max_active: int | None) -> int:
    """Slots for the active set: at most ``min(n, m_total)`` rows can be independent and
    active; by default ``max(128, n // 4)`` of them (the Schur complement is factored once
    per iteration, so its size is what an iteration costs beyond the products)."""
    cap = max(1, min(n, m_total))
    return min(cap, max(128, n // 4) if max_active is None else max_active)


class WorkingSet(NamedTuple):
    r"""An active set to start from: the row in each slot (``-1`` free; the used slots lead),
    its side (+1 upper, -1 lower bound), the diagonal of :math:`S = N_\mathcal A H N_\mathcal A^\top`
    (its scale, to judge the factor's conditioning) and the Cholesky factor of :math:`S`
    (identity on the free slots; ``S`` itself is never needed). :func:`solve` returns its
    final one; it starts the next QP with the same ``P`` and rows at no set-up cost.
    ``Y`` :math:`= N_\mathcal A H` ``(k, n)`` when the set-up has no Gram matrix (a per-QP
    ``P``: products with the slots go through ``Y`` instead of two triangular solves)."""

    idx: jax.Array
    side: jax.Array
    s_diag: jax.Array
    L: jax.Array
    Y: jax.Array | None = None


def empty_working_set(k: int, n: int | None = None, dtype=jnp.float64) -> WorkingSet:
    """No row active, ``k`` slots (see :func:`slots`); with ``n``, room for ``Y`` (for a
    set-up without the Gram matrix)."""
    Y = None if n is None else jnp.zeros((k, n), dtype)
    return WorkingSet(jnp.full(k, -1, jnp.int32), jnp.ones(k, dtype), jnp.zeros(k, dtype),
                      jnp.eye(k, dtype=dtype), Y)


def _set_from_multipliers(rows: Rows, kept: Setup, warm_z, k):
    """The rows with the ``k`` largest nonzero multipliers in ``warm_z`` (its sign gives the
    side), with their :math:`S` and its factor; where their normals are linearly dependent
    (a degenerate guess, e.g. an interior-point crash start at a vertex), only an
    independent subset of them, chosen by a QR factorisation with column pivoting."""
    mag = jnp.abs(warm_z)
    value, idx = jax.lax.top_k(jnp.where(mag > 1e-9 * jnp.max(mag, initial=0.0), mag, -1.0), k)
    idx = jnp.where(value > 0, idx, -1).astype(jnp.int32)
    side = jnp.where(warm_z[jnp.maximum(idx, 0)] > 0, 1.0, -1.0)

    def build(idx, side, rows, kept):
        used = idx >= 0
        NA = rows.normals(idx, side, kept.norms)
        Y = solve_rows(kept, rows, jnp.maximum(idx, 0), jnp.where(used, side / kept.norms[jnp.maximum(idx, 0)], 0.0),
                        NA, count=jnp.sum(used))
        S = NA @ Y  # (cheaper on the letter than a 4-D gather of S from the Gram matrix)
        return NA, WorkingSet(idx, side, jnp.diagonal(S), factor(S, used), Y.T if kept.gram is None else None)

    NA, ws = build(idx, side, rows, kept)

    def independent(ws, NA, matrices, kept):  # (under vmap, batched data must come in as arguments)
        R, pivots = _linalg.qr_pivoted(NA.T)
        d = jnp.abs(jnp.diagonal(R))
        keep = jnp.zeros(k, bool).at[pivots].set(d > 1e-6 * jnp.max(d, initial=0.0)) & (ws.idx >= 0)
        order = jnp.argsort(~keep, stable=True)
        return build(jnp.where(keep[order], ws.idx[order], -1), ws.side[order], Rows(*matrices, rows.bands), kept)[1]

    return _linalg.where_needed(independent)(~well_conditioned(ws.L, ws.s_diag), ws, NA, (rows.A, rows.C, rows.dense), kept)


def solve(qp: QP, warm_z: jax.Array, kept: Setup, active: jax.Array, *,
          start: WorkingSet | None = None, bands: Bands | None = None, max_iter: int = 1000,
          rtol: float = 1e-11, max_active: int | None = None, max_prox: int = 200):
    r"""Solve one QP (vmap for batches). ``warm_z`` ``(n_eq + m + n,)``: multipliers of a
    previous solve (their signs give the starting active set), unless ``start``, the
    :class:`WorkingSet` of a previous solve with the same ``P`` and rows, is given. Returns
    ``(x, z, code, iterations, working_set)`` with ``z`` over ``[A; C; I]`` (positive at an
    upper bound).

    A semi-definite ``P`` (``kept.rho > 0``) is solved by proximal point iterations
    :math:`x_{j+1} = \arg\min \tfrac12 x^\top P x + q^\top x + \tfrac\rho2\|x - x_j\|^2`
    over the same rows, each hot-started from the last, until
    :math:`\|x_{j+1} - x_j\|_\infty \le 10\,\mathrm{rtol}\,\max(\|x_{j+1}\|_\infty, \mathrm{rtol})`
    (``MAX_ITER`` after ``max_prox`` of them, e.g. for an unbounded QP)."""
    rows = Rows(qp.A, qp.C, kept.dense, bands)
    if start is None:
        n = qp.q.shape[0]
        start = _set_from_multipliers(rows, kept, warm_z, slots(n, warm_z.shape[0], max_active))
    elif kept.gram is not None:
        start = start._replace(Y=None)  # products with the slots use the shared H
    elif start.Y is None:
        NA = rows.normals(start.idx, start.side, kept.norms)
        start = start._replace(Y=solve_leading(kept, NA, jnp.sum(start.idx >= 0)).T)
    inner = functools.partial(_solve_definite, qp, kept, rows, rtol=rtol)
    prox = kept.rho > 0

    def running(c):
        _, _, code, iters, j, moved, _ = c
        more = prox & active & (code == SOLVED) & moved & (j < max_prox) & (iters < max_iter)
        return (j == 0) | more

    def again(c):  # the first pass is the plain solve (x = 0, or rho = 0): one copy of the loop
        x, _, _, iters, j, _, ws = c
        x1, z1, code, it, ws = inner(qp.q - kept.rho * x, ws, active, max_iter - iters)
        moved = jnp.max(jnp.abs(x1 - x)) > 10 * rtol * jnp.maximum(jnp.max(jnp.abs(x1)), rtol)
        return x1, z1, code, iters + it, j + 1, moved, ws

    init = (jnp.zeros_like(qp.q), jnp.zeros_like(warm_z), jnp.int32(SOLVED), jnp.int32(0),
            jnp.int32(0), True, start)
    x, z, code, iters, _, moved, ws = jax.lax.while_loop(running, again, init)
    code = jnp.where(prox & active & moved & (code == SOLVED), MAX_ITER, code)
    ws = jax.tree.map(lambda a, b: jnp.where(active, a, b), ws, start)
    return x, z, code, iters, ws


class _Loop(NamedTuple):
    """One QP as the loop sees it: its rows normalised, with the set-up ``kept`` for
    :math:`P + \rho I` and the unconstrained minimiser :math:`x_0` of the linear term."""

    qp: QP
    kept: Setup
    rows: Rows
    lo: jax.Array  # (m_total,) normalised lower bounds of [A; C; I]
    hi: jax.Array
    x0: jax.Array
    rtol: float

    @property
    def m_total(self) -> int:
        return self.lo.shape[0]

    def bound_of(self, i, s):
        return jnp.where(s > 0, self.hi[i], -self.lo[i])

    # products with the slots' normals go through the rows (banded, shared by a batch):
    # the loop's state holds no (k, n) array, which vmap would copy at every iteration
    def normals_times(self, v, idx, side):  # N_A v
        g = self.rows.matvec(v) / self.kept.norms
        return jnp.where(idx >= 0, side * g[jnp.maximum(idx, 0)], 0.0)

    def normals_t_times(self, w, idx, side):  # N_A^T w
        z = jnp.zeros(self.m_total, self.x0.dtype).at[jnp.where(idx >= 0, idx, self.m_total)].add(
            side * w / self.kept.norms[jnp.maximum(idx, 0)], mode="drop")
        return self.rows.rmatvec(z)

    def h_normals_t(self, w, idx, side, Y):  # H N_A^T w
        return w @ Y if Y is not None else self.kept.solve_P(self.normals_t_times(w, idx, side))


def _solve_definite(qp: QP, kept: Setup, rows: Rows, q: jax.Array, start: WorkingSet,
                    active: jax.Array, max_iter, *, rtol: float):
    """The dual active-set method for ``P + rho I`` (``kept``) and linear term ``q``, from
    the working set ``start``."""
    norms = kept.norms
    lo = jnp.concatenate([qp.b, qp.l, qp.lb]) / norms
    hi = jnp.concatenate([qp.b, qp.u, qp.ub]) / norms
    loop = _Loop(qp, kept, rows, lo, hi, -kept.solve_P(q), rtol)
    state = _first_state(loop, start, active)
    state = jax.lax.while_loop(lambda st: ~st.done & ~st.full, lambda st: _iteration(loop, st, max_iter), state)
    x, z, code, iters, ws = _finish(loop, state, q)
    x = jnp.where(active, x, 0.0)
    z = jnp.where(active, z, 0.0)
    code = jnp.where(active, code, SOLVED)
    return x, z, code, iters, ws


def _first_state(loop: _Loop, start: WorkingSet, active) -> _State:
    """The hot start: the working set ``start``, pruned until its multipliers are >= 0."""
    kept, dtype, m_total = loop.kept, loop.x0.dtype, loop.m_total
    idx, side, s_diag, L, Y = start
    k0 = idx.shape[0]
    idx = jnp.where(active, idx, -1)
    used = idx >= 0
    bound = loop.bound_of(jnp.maximum(idx, 0), side)
    bad = used & ~jnp.isfinite(bound)  # a row whose bound went away leaves first
    rhs = loop.normals_times(loop.x0, idx, side) - jnp.where(used & ~bad, bound, 0.0)

    def prune(c):  # every row with a negative multiplier leaves, then the rest are solved again
        idx, side, s_diag, L, rhs, bad, Y, _, _ = c
        used = idx >= 0
        mu = schur_solve(L, used, rhs)
        leave = used & (bad | (mu < 0))
        vectors = [(idx, -1), (side, 1.0), (s_diag, 0.0), (rhs, 0.0)] + ([] if Y is None else [(Y, 0.0)])
        L, (idx, side, s_diag, rhs, *Y) = moved_where(keep_slots, jnp.any(leave), L, used & ~leave, vectors)
        return idx, side, s_diag, L, rhs, jnp.zeros_like(bad), Y[0] if Y else None, mu, jnp.any(leave)

    idx, side, s_diag, L, _, _, Y, mu, _ = jax.lax.while_loop(
        lambda c: c[-1], prune, (idx, side, s_diag, L, rhs, bad, Y, jnp.zeros(k0, dtype), True))
    used = idx >= 0
    well = well_conditioned(L, s_diag)
    used &= well  # an ill-conditioned warm set: start cold
    L = jnp.where(well, L, jnp.eye(k0, dtype=dtype))
    mu = jnp.where(used, mu, 0.0)
    idx = jnp.where(used, idx, -1)
    x = loop.x0 - loop.h_normals_t(mu, idx, side, Y)
    in_set = jnp.zeros(m_total, bool).at[jnp.where(used, idx, m_total)].set(True, mode="drop")
    inverted = jnp.any(loop.lo > loop.hi)  # a row with l > u: no point satisfies it
    return _State(
        x=x, idx=idx, side=side, mu=mu, s_diag=s_diag, Y=Y, L=L, in_set=in_set,
        pend=jnp.int32(-1), pend_side=jnp.asarray(1.0, dtype), mu_p=jnp.asarray(0.0, dtype),
        y_p=jnp.zeros_like(loop.x0), col_p=jnp.zeros(k0, dtype), d_p=jnp.asarray(1.0, dtype), it=jnp.int32(0),
        code=jnp.int32(jnp.where(kept.ok, jnp.where(inverted, INFEASIBLE, SOLVED), ERROR)),
        done=~active | ~kept.ok | inverted, full=jnp.asarray(False),
    )


def _iteration(loop: _Loop, st: _State, max_iter) -> _State:
    """One iteration: the most violated row (unless one is pending), then one step towards
    it, which adds it (full step) or drops the blocking row (partial step)."""
    kept, rows, norms, m_total, lo, hi = loop.kept, loop.rows, loop.kept.norms, loop.m_total, loop.lo, loop.hi
    used = st.idx >= 0
    # 1. a new violated row, if none is pending
    scale = jnp.linalg.norm(st.x)
    new = st.pend < 0

    def most_violated(dense_rows):
        """The most violated row (and its violation, its side), looking at the rows with a
        dense part only with ``dense_rows``."""
        g = rows.matvec(st.x, dense_rows) / norms
        v_hi, v_lo = g - hi, lo - g
        tol = loop.rtol * (scale + jnp.where(v_hi >= v_lo, jnp.abs(jnp.where(jnp.isfinite(hi), hi, 0.0)),
                                             jnp.abs(jnp.where(jnp.isfinite(lo), lo, 0.0))))
        skip = st.in_set if dense_rows else st.in_set | rows.dense_mask()
        viol = jnp.where(skip, -jnp.inf, jnp.maximum(v_hi, v_lo) - tol)
        p = jnp.argmax(viol).astype(jnp.int32)
        return p, viol[p], jnp.where(v_hi[p] >= v_lo[p], 1.0, -1.0)

    if kept.gram is None and rows.dense.size + rows.A.size > DEFER_DENSE:
        # without a Gram matrix a product with the dense rows reads all of them: they are
        # looked at only when no other row is violated (any violated row may enter)
        p, worst, s_new = most_violated(False)
        p, worst, s_new = jax.lax.cond(new & ~(worst > 0), lambda: most_violated(True), lambda: (p, worst, s_new))
    else:
        p, worst, s_new = most_violated(True)
    optimal = new & ~(worst > 0)
    pend = jnp.where(new, p, st.pend)
    pend_side = jnp.where(new, s_new, st.pend_side)
    mu_p = jnp.where(new, 0.0, st.mu_p)
    n_pend = rows.normals(pend[None], pend_side[None], norms)
    y_new = solve_rows(kept, rows, pend[None], (pend_side / norms[pend])[None], n_pend)[:, 0]
    y_p = jnp.where(new, y_new, st.y_p)
    if st.Y is not None:  # N_A H n_new and n_new^T H n_new
        col_new, d_new = jnp.where(used, st.Y @ n_pend[0], 0.0), jnp.dot(n_pend[0], y_new)
    else:
        col_new, d_new = gram_column(kept, rows, st.idx, jnp.where(used, st.side / norms[jnp.maximum(st.idx, 0)], 0.0),
                                     pend, pend_side / norms[pend])
    col_p = jnp.where(new, col_new, st.col_p)
    d_p = jnp.where(new, d_new, st.d_p)
    # 2. one step towards it: dx = H (n_p - N_A^T r), n_p^T dx = d_p - col_p^T r
    w, r = forward_back(st.L, used, col_p)
    dx = y_p - loop.h_normals_t(r, st.idx, st.side, st.Y)
    theta = d_p - jnp.dot(w, w)  # = d_p - col_p^T r
    reach = theta > 1e-14 * jnp.maximum(d_p, 1e-300)
    v = jnp.dot(n_pend[0], st.x) - loop.bound_of(pend, pend_side)
    t_full = jnp.where(reach, jnp.maximum(v, 0.0) / jnp.where(reach, theta, 1.0), jnp.inf)
    blocking = used & (r > 1e-12 * jnp.max(jnp.abs(r), initial=0.0))
    ratios = jnp.where(blocking, st.mu / jnp.where(blocking, r, 1.0), jnp.inf)
    j = jnp.argmin(ratios)
    t_drop = ratios[j]
    add = t_full <= t_drop
    infeasible = ~jnp.isfinite(jnp.minimum(t_full, t_drop))
    free = jnp.argmin(used)  # first free slot
    overflow = add & used[free] & ~optimal
    stop = optimal | infeasible | overflow
    t = jnp.where(stop, 0.0, jnp.minimum(t_full, t_drop))
    x = jnp.where(reach, st.x - t * dx, st.x)
    mu = jnp.maximum(st.mu - t * r, 0.0)
    mu_p = mu_p + t
    # 3. add p into the first free slot (one row of the factor: bordering),
    # or drop the blocking row (the slots after it move down one)
    do_add = add & ~stop
    do_drop = ~add & ~stop

    def into_free(a, value):  # the free slot's entry (a row of L or Y) only: no copy of a
        return a.at[free].set(jnp.where(do_add, value, a[free]))

    L = into_free(st.L, w.at[free].set(jnp.sqrt(jnp.maximum(theta, 0.0))))  # bordering
    s_diag, idx, side = into_free(st.s_diag, d_p), into_free(st.idx, pend), into_free(st.side, pend_side)
    mu = into_free(mu, mu_p)
    Y = None if st.Y is None else into_free(st.Y, y_p)
    rest = [(idx, -1), (side, 1.0), (mu, 0.0), (col_p, 0.0), (s_diag, 0.0)] + ([] if Y is None else [(Y, 0.0)])
    L, moved = moved_where(drop_slot, do_drop, L, j, rest)
    idx, side, mu, col_p, s_diag = moved[:5]
    Y = None if Y is None else moved[5]
    gone = jnp.where(do_drop, st.idx[j], m_total)
    in_set = st.in_set.at[jnp.where(do_add, pend, m_total)].set(True, mode="drop")
    in_set = in_set.at[gone].set(False, mode="drop")
    it = st.it + jnp.where(stop, 0, 1).astype(jnp.int32)
    code = jnp.where(infeasible & ~optimal, INFEASIBLE, SOLVED)
    code = jnp.where(it >= max_iter, MAX_ITER, code)
    done = (optimal | infeasible | (it >= max_iter)) & ~overflow
    done |= ~jnp.all(jnp.isfinite(x))
    code = jnp.where(jnp.all(jnp.isfinite(x)), code, ERROR)
    return _State(x, idx, side, mu, s_diag, Y, L, in_set,
                  jnp.where(do_add | optimal, -1, pend).astype(jnp.int32), pend_side, mu_p,
                  y_p, col_p, d_p, it, code.astype(jnp.int32), done, overflow)


def _finish(loop: _Loop, st: _State, q):
    """Re-solve the final active set and refine once with P itself:
    ``(x, z, code, iterations, working set)``."""
    kept, qp, x0 = loop.kept, loop.qp, loop.x0
    used = st.idx >= 0
    L = st.L
    beta = jnp.where(used, loop.bound_of(jnp.maximum(st.idx, 0), st.side), 0.0)
    mu = schur_solve(L, used, loop.normals_times(x0, st.idx, st.side) - beta)
    x = x0 - loop.h_normals_t(mu, st.idx, st.side, st.Y)
    r1 = qp.P @ x + kept.rho * x + q + loop.normals_t_times(mu, st.idx, st.side)
    r2 = jnp.where(used, loop.normals_times(x, st.idx, st.side) - beta, 0.0)
    h_r1 = st.Y @ r1 if st.Y is not None else loop.normals_times(kept.solve_P(r1), st.idx, st.side)
    dmu = schur_solve(L, used, r2 - h_r1)
    x = x - kept.solve_P(r1 + loop.normals_t_times(dmu, st.idx, st.side))
    mu = mu + dmu
    z = jnp.zeros(loop.m_total, x0.dtype).at[jnp.where(used, st.idx, loop.m_total)].add(
        jnp.where(used, st.side * mu / kept.norms[jnp.maximum(st.idx, 0)], 0.0), mode="drop")
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(z))
    code = jnp.where(st.full, SLOTS, jnp.where(finite & st.done, st.code, ERROR))
    return x, z, code, st.it, WorkingSet(st.idx, st.side, st.s_diag, L, st.Y)
