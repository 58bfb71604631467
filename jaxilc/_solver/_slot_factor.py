r"""The Cholesky factor of the active set's :math:`S = N_\mathcal A H N_\mathcal A^\top`, kept
in fixed slots (the used ones leading, the identity on the free ones): solves with it, a
row joining (bordering), one leaving (a rank-one update) and many leaving at once."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxilc import _linalg


def _masked(S, used):
    both = used[:, None] & used[None, :]
    return jnp.where(both, S, 0.0) + jnp.diag(jnp.where(used, 0.0, 1.0))


def factor(S, used):
    return _linalg.cholesky(_masked(S, used))


@jax.custom_batching.custom_vmap
def forward_back(L, used, col):
    r""":math:`w = L^{-1}c` and :math:`r = L^{-\top}w = S^{-1}c` on the used slots (the
    leading ones; ``L`` is the identity on the others). One problem: LAPACK's triangular
    solves. A batch: substitution over the rows up to the most used slots of any member,
    every member at once (about as fast, in the case study's batched studies, as one
    LAPACK call a member: docs/developer.md)."""
    w = jnp.where(used, _linalg.solve_lower(L, jnp.where(used, col, 0.0)), 0.0)
    r = jnp.where(used, _linalg.solve_lower_t(L, w), 0.0)
    return w, r


@forward_back.def_vmap
def _forward_back_batched(axis_size, in_batched, L, used, col):
    L, used, col = (a if b else jnp.broadcast_to(a, (axis_size, *a.shape)) for a, b in zip((L, used, col), in_batched))
    rows = jnp.max(jnp.sum(used, axis=1))
    diag = jnp.diagonal(L, axis1=1, axis2=2)
    c = jnp.where(used, col, 0.0)

    def forward(i, w):  # w_i = (c_i - L_i: w) / L_ii, rows read whole (w_j = 0 for j >= i)
        return w.at[:, i].set((c[:, i] - jnp.einsum("bj,bj->b", L[:, i], w)) / diag[:, i])

    def back(t, r):  # column sweep: r_i /= L_ii, then r_:i -= r_i L_i,:i
        i = rows - 1 - t
        ri = r[:, i] / diag[:, i]
        return r.at[:, i].set(ri) - jnp.where(jnp.arange(L.shape[1]) < i, ri[:, None] * L[:, i], 0.0)

    w = jnp.where(used, jax.lax.fori_loop(0, rows, forward, jnp.zeros_like(c)), 0.0)
    r = jnp.where(used, jax.lax.fori_loop(0, rows, back, w), 0.0)
    return (w, r), (True, True)


def _rank_one_update(L, v):
    r"""Lower :math:`L'` with :math:`L'L'^\top = LL^\top + vv^\top`: with :math:`w = L^{-1}v`,
    :math:`I + ww^\top = MM^\top` has :math:`M_{jj} = \sqrt{t_j/t_{j-1}}`,
    :math:`M_{ij} = w_i\beta_j` (:math:`i > j`), :math:`\beta_j = w_j/\sqrt{t_j t_{j-1}}`,
    :math:`t_j = 1 + \sum_{l \le j} w_l^2`, and :math:`L' = LM` costs :math:`O(k^2)`
    (Gill, Golub, Murray and Saunders 1974)."""
    w = _linalg.solve_lower(L, v)
    t = 1.0 + jax.lax.associative_scan(jnp.add, w**2)  # (XLA's cumsum is quadratic on the CPU)
    t_prev = jnp.concatenate([jnp.ones(1, t.dtype), t[:-1]])
    Lw = L * w[None, :]
    after = jax.lax.associative_scan(jnp.add, Lw, reverse=True, axis=1) - Lw  # sum over l > j
    return jnp.tril(L * jnp.sqrt(t / t_prev)[None, :] + after * (w / jnp.sqrt(t * t_prev))[None, :])


def drop_slot(L, j, vectors):
    r"""Slot ``j`` leaves: the slots after it move down one (the free one goes last), and
    the factor loses row and column ``j``; the rows below then need
    :math:`L_{33}'L_{33}'^\top = L_{33}L_{33}^\top + l_{32}l_{32}^\top` (:func:`_rank_one_update`).
    ``vectors``: ``(array, value for the freed slot)`` pairs, their rows permuted alike."""
    k = L.shape[0]
    pos = jnp.arange(k)
    perm = jnp.where(pos < j, pos, pos + 1).at[k - 1].set(j)
    last = pos == k - 1
    Ls = L[perm][:, perm]
    v = jnp.where(last, 0.0, Ls[:, k - 1])
    Ls = jnp.where(last[None, :] | last[:, None], jnp.where(last[None, :] & last[:, None], 1.0, 0.0), Ls)
    moved = [jnp.where(last.reshape(-1, *(1,) * (a.ndim - 1)), fill, a[perm]) for a, fill in vectors]
    return _rank_one_update(Ls, v), moved


def keep_slots(L, keep, vectors):
    r"""Only the slots where ``keep`` holds stay, moved to the front in their order; the
    factor of their :math:`S` (a principal submatrix of :math:`LL^\top`) is computed afresh:
    :math:`O(k^3)` once, where many rows leave at once (a hot start from a QP whose inputs
    swung across the limits drops hundreds) instead of a rank-one update per leaving row.
    ``vectors``: ``(array, value for a freed slot)`` pairs, their rows moved alike."""
    order = jnp.argsort(~keep, stable=True)
    kept = keep[order]
    S = (L @ L.T)[order][:, order]
    moved = [jnp.where(kept.reshape(-1, *(1,) * (a.ndim - 1)), a[order], fill) for a, fill in vectors]
    return factor(S, kept), moved


def moved_where(move, pred, L, arg, vectors):
    """``move(L, arg, vectors)`` (:func:`drop_slot` or :func:`keep_slots`) where ``pred``
    holds (else everything unchanged), computed only then: under ``vmap``, when some member
    needs it (see :func:`_linalg.where_needed`)."""
    fills = tuple(fill for _, fill in vectors)

    def moved(working, arg):
        L, out = move(working[0], arg, list(zip(working[1:], fills)))
        return (L, *out)

    L, *out = _linalg.where_needed(moved)(pred, (L, *(a for a, _ in vectors)), arg)
    return L, out


def schur_solve(L, used, rhs):
    """:math:`S^{-1}` rhs on the used slots (zero elsewhere), ``L`` from :func:`factor`."""
    return forward_back(L, used, rhs)[1]


def well_conditioned(L, s_diag):
    """Whether the factor ``L`` of :math:`S` is finite and its pivots are not negligible."""
    return jnp.all(jnp.isfinite(L)) & (jnp.min(jnp.diagonal(L)) ** 2 > 1e-13 * jnp.max(s_diag, initial=1.0))
