r"""Dense factorisations that stay safe under ``vmap`` on the CPU.

jaxlib (0.10.2 seen) runs a *batched* LAPACK call (Cholesky, triangular solve, LU,
eigh, …) by splitting the batch into tasks on XLA's intra-op thread pool and blocking
the calling pool thread until they finish. When every pool thread is inside such a
call (two concurrent batched factorisations on a 2-core machine, e.g. in a vmapped
while loop) nobody is left to run the tasks and the process waits forever at 0 % CPU.
The functions here therefore run the batch member by member (:func:`jax.lax.map`):
each LAPACK call sees one matrix and runs inline, and the loop costs what jaxlib's own
serial path costs.

They have no reverse-mode rule of their own unless stated: use them where the caller
differentiates by other means (the QP's implicit VJP) or not at all.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap


def one_at_a_time(f):
    """``f`` whose batching rule maps it over the batch instead of batching its
    LAPACK calls (the arguments that are not batched are shared by every member)."""
    g = custom_vmap(f)

    @g.def_vmap
    def _rule(axis_size, in_batched, *args):
        leaves, tree = jax.tree_util.tree_flatten(args)
        flags = jax.tree_util.tree_leaves(in_batched)

        def member(batched):
            it = iter(batched)
            return g(*tree.unflatten([next(it) if b else a for a, b in zip(leaves, flags)]))

        out = jax.lax.map(member, [a for a, b in zip(leaves, flags) if b])
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return g


def where_needed(f, *, one_by_one: bool = False):
    """``g(pred, state, *extra)`` = ``f(state, *extra)`` where ``pred`` holds, else ``state``
    (``f`` returns ``state``'s structure), and ``f`` runs only where it is needed: a
    ``lax.cond`` for one problem; under ``vmap`` (nested too) one ``cond`` on whether *any*
    member needs it, the members that do not need it keeping their values. (``vmap`` of a
    ``cond`` with a batched predicate runs both branches for every member.)

    ``one_by_one``: under ``vmap`` the members that need ``f`` run it one after another,
    unbatched (a :func:`jax.lax.map` of the ``cond``): for a rare, heavy ``f`` whose batched
    form would cost more to trace and compile than it saves."""

    def plain(pred, state, extra):
        return jax.lax.cond(pred, lambda s, e: f(s, *e), lambda s, e: s, state, extra)

    g = custom_vmap(plain)

    @g.def_vmap
    def _rule(axis_size, in_batched, pred, state, extra):
        batched_pred, batched_state, batched_extra = in_batched

        def grow(a, b):
            return a if b else jnp.broadcast_to(a, (axis_size, *jnp.shape(a)))

        pred = grow(pred, batched_pred)
        state = jax.tree.map(grow, state, batched_state)
        if one_by_one:
            flat, tree = jax.tree.flatten(extra)
            flags = jax.tree.leaves(batched_extra)

            def member(args):
                p, s, batched = args
                it = iter(batched)
                return g(p, s, tree.unflatten([next(it) if b else a for a, b in zip(flat, flags)]))

            out = jax.lax.map(member, (pred, state, [a for a, b in zip(flat, flags) if b]))
        else:
            axes = jax.tree.map(lambda b: 0 if b else None, batched_extra)

            def taken(state, pred, extra):
                new = jax.vmap(lambda s, e: f(s, *e), in_axes=(0, axes))(state, extra)
                return jax.tree.map(
                    lambda a, b: jnp.where(pred.reshape(-1, *(1,) * (a.ndim - 1)), a, b), new, state)

            out = where_needed(taken)(jnp.any(pred), state, pred, extra)
        return out, jax.tree.map(lambda _: True, out)

    return lambda pred, state, *extra: g(pred, state, extra)


@one_at_a_time
def cholesky(A: jax.Array) -> jax.Array:
    """Lower Cholesky factor :math:`L L^\\top = A` (NaN where ``A`` is not ≻ 0) of a
    symmetric ``A``, read from its upper triangle: LAPACK reads a column-major matrix, so
    the row-major ``A`` passes as :math:`A^\\top` with no copy (``jnp.linalg.cholesky``
    would first symmetrise ``A``, a transposed pass over it)."""
    return jax.lax.linalg.cholesky(A.T, symmetrize_input=False)


# The triangular solves run on L^T, upper: LAPACK reads a column-major matrix, so a
# row-major L passes as L^T with no copy, where L itself costs a transposed copy a call
# (3 MB for the 628 slots of the case study's active set, every iteration).

@one_at_a_time
def solve_lower(L: jax.Array, b: jax.Array) -> jax.Array:
    """:math:`x = L^{-1} b` for a lower triangular ``L``."""
    return jax.scipy.linalg.solve_triangular(L.T, b, lower=False, trans=1)


@one_at_a_time
def solve_lower_t(L: jax.Array, b: jax.Array) -> jax.Array:
    """:math:`x = L^{-\\top} b` for a lower triangular ``L``."""
    return jax.scipy.linalg.solve_triangular(L.T, b, lower=False)


@one_at_a_time
def cho_solve(L: jax.Array, b: jax.Array) -> jax.Array:
    """:math:`x = (L L^\\top)^{-1} b` for a lower factor ``L``."""
    return solve_lower_t(L, solve_lower(L, b))


@one_at_a_time
def solve(A: jax.Array, b: jax.Array) -> jax.Array:
    """:math:`x = A^{-1} b` (LU with partial pivoting)."""
    return jnp.linalg.solve(A, b)


@one_at_a_time
def qr_pivoted(A: jax.Array):
    r"""``R`` and the pivots of :math:`A\Pi = QR` with column pivoting (LAPACK's geqp3):
    the :math:`|R_{jj}|` do not increase, so the leading pivot columns are the most
    independent."""
    R, pivots = jax.scipy.linalg.qr(A, mode="r", pivoting=True)
    return R, pivots


@one_at_a_time
def _eigh(M):
    w, V = jnp.linalg.eigh(M)
    return w, V


@jax.custom_jvp
def eigh(M: jax.Array):
    """Eigen-decomposition :math:`M = V \\operatorname{diag}(w) V^\\top` of a symmetric
    ``M``, ``w`` ascending. Differentiable (forward and reverse): with
    :math:`\\dot M_V = V^\\top \\dot M V`, :math:`\\dot w = \\operatorname{diag}(\\dot M_V)` and
    :math:`\\dot V = V (F \\circ \\dot M_V)`, :math:`F_{ij} = 1/(w_j - w_i)` off the diagonal."""
    return _eigh(M)


@eigh.defjvp
def _eigh_jvp(primals, tangents):
    (M,), (dM,) = primals, tangents
    w, V = eigh(M)
    dMV = V.T @ (0.5 * (dM + dM.T)) @ V
    gap = w[None, :] - w[:, None]
    F = jnp.where(gap == 0, 0.0, 1.0 / jnp.where(gap == 0, 1.0, gap))
    return (w, V), (jnp.diagonal(dMV), V @ (F * dMV))
