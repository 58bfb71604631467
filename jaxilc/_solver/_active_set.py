r"""A dual active-set QP solver (Goldfarb–Idnani) that runs inside XLA.

For :math:`\min \tfrac12 x^\top P x + q^\top x` with :math:`P \succ 0` and rows
:math:`lo \le c_i^\top x \le hi` (the equalities, the two-sided rows and the box of a
:class:`~jaxilc.QP`, each row normalised to :math:`\|c_i\| = 1`). With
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
- Hot start: the previous QP's :class:`WorkingSet` (same ``P`` and rows: the factor is
  reused as is) or else its multipliers give the first active set; rows whose multiplier
  is negative in the new QP are dropped, all at once (the survivors' factor computed
  afresh), until the start is dual feasible.
- The active set lives in ``max_active`` slots (default ``max(128, n/4)``, never more
  than ``n``): a QP whose active set outgrows them stops with the code ``SLOTS``, never
  with a wrong answer; :func:`jaxilc.solve_qp` then solves it again from the
  interior-point crash start with a slot for every row that can be active.

The final active set is re-solved once and refined with one Newton step on the KKT
system with :math:`P` itself, so the answer does not carry the inverse's round-off.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc import _linalg
from jaxilc._qp import QP
from jaxilc._solver._status import QPStatus

# Codes returned by :func:`solve`: the QPStatus codes, and SLOTS, its own: the active set
# outgrew the slots (the caller hands the QP on to a solve with more of them).
SOLVED, MAX_ITER, INFEASIBLE, ERROR = (int(s) for s in (QPStatus.SOLVED, QPStatus.MAX_ITER, QPStatus.PRIMAL_INFEASIBLE,
                                                         QPStatus.SOLVER_ERROR))
SLOTS = 8
assert SLOTS not in set(QPStatus)


@dataclasses.dataclass(frozen=True)
class Bands:
    r"""Declares that the leading rows of ``C`` are :math:`\mathrm{kron}(D_n, I_{m_u})/dt^n`
    for each ``n`` in ``orders`` (stacked in that order), so products with them are
    differences. Static (hashable).

    ``step_scale``: the QP has one variable after the samples, a robust step's scale
    :math:`t` (:func:`jaxilc._robust.robust_output_rows`), and the rows after the banded ones
    are laid out as that function builds them: :math:`2 n_u` trust rows
    :math:`e_b + c_r e_t` (twice over the samples), then two halves of equal size whose rows
    agree but for their coefficient on :math:`t` (a vertex's upper and lower rows,
    :math:`g_j \pm c_r e_t`). Each such row is then a unit vector or one shared dense row,
    plus a multiple of :math:`e_t`: the dense basis holds each :math:`g_j` once."""

    orders: tuple[int, ...]
    n_inputs: int
    dt: float
    step_scale: bool = False

    @property
    def extra(self) -> int:
        """Variables after the samples."""
        return int(self.step_scale)

    @property
    def n_atoms(self) -> int:
        """The most basis vectors a row combines (:meth:`_Rows.atoms`)."""
        return max(max(self.orders, default=0) + 1, 1 + self.extra)

    def n_samples(self, n: int) -> int:
        return (n - self.extra) // self.n_inputs

    def n_rows(self, n: int) -> int:
        N = self.n_samples(n)
        return sum((N - k) * self.n_inputs for k in self.orders)

    def apply(self, x: jax.Array) -> jax.Array:
        X = x[: x.shape[0] - self.extra].reshape(-1, self.n_inputs)
        parts = [jnp.diff(X, n=k, axis=0).ravel() / self.dt**k for k in self.orders]
        return jnp.concatenate(parts) if parts else jnp.zeros((0,), x.dtype)

    def n_trust(self, n: int) -> int:
        """Trust rows after the banded ones (``step_scale``)."""
        return 2 * (n - self.extra) if self.step_scale else 0

    def norms(self, n: int) -> np.ndarray:
        r"""Banded rows' norms: :math:`\sqrt{\binom{2n}{n}}/dt^n` for every row of order ``n``."""
        N = self.n_samples(n)
        parts = [
            np.full((N - k) * self.n_inputs, math.sqrt(math.comb(2 * k, k)) / self.dt**k)
            for k in self.orders
        ]
        return np.concatenate(parts) if parts else np.zeros((0,))


class Setup(NamedTuple):
    r"""What a QP's ``P`` and rows fix: the Cholesky factor ``L`` of :math:`P + \rho I` with
    ``rho`` 0 when ``P ≻ 0`` (else the proximal weight), whether it exists (``ok``), the
    norms of the rows ``[A; C; I]``, the dense rows of the basis (:func:`_dense_basis`) and, for a set-up
    kept over many QPs (``setup(..., gram=True)``), :math:`H = (P + \rho I)^{-1}` and the
    rows' Gram matrix."""

    L: jax.Array
    ok: jax.Array
    rho: jax.Array
    norms: jax.Array
    dense: jax.Array
    H: jax.Array | None = None
    gram: jax.Array | None = None

    def solve_P(self, b: jax.Array) -> jax.Array:
        r""":math:`(P + \rho I)^{-1} b`: a product with ``H`` where kept, else two
        triangular solves (cheaper than forming the inverse for one QP)."""
        return self.H @ b if self.H is not None else _linalg.cho_solve(self.L, b)


# P counts as positive definite when its Cholesky pivots stay above this fraction of the
# largest (a condition number below about 1e14); otherwise rho = PROX * max(diag P).
PIVOT, PROX = 1e-7, 1e-8


def _cholesky(P):
    L = _linalg.cholesky(P)
    d = jnp.diagonal(L)
    ok = jnp.all(jnp.isfinite(L)) & (jnp.min(d) > PIVOT * jnp.max(jnp.abs(d)))
    return jnp.where(ok, L, jnp.eye(P.shape[0], dtype=P.dtype)), ok


@_linalg.one_at_a_time  # member by member, so that the second factorisation is rare
def _proximal_cholesky(P):
    L, definite = _cholesky(P)
    rho = jnp.where(definite, 0.0, PROX * jnp.max(jnp.abs(jnp.diagonal(P)), initial=1.0))

    def regularised():
        L, ok = _cholesky(P + rho * jnp.eye(P.shape[0], dtype=P.dtype))
        return L, ok

    L, ok = jax.lax.cond(definite, lambda: (L, definite), regularised)
    return L, ok, rho


# the largest basis (n + dense rows) whose Gram matrix setup(gram=True) keeps (128 MB)
GRAM_MAX = 4096


def setup(qp: QP, bands: Bands | None = None, gram: bool = False) -> Setup:
    r"""The Cholesky factor of ``P`` (of :math:`P + \rho I` for the proximal iterations
    when ``P`` is only semi-definite) and the row data of ``qp``: once per run when only
    ``q`` and the bounds change.

    ``gram`` (worth it when the set-up serves many QPs): also form
    :math:`H = (P + \rho I)^{-1}` and keep :math:`K = B H B^\top` for the basis
    :math:`B = [I; A; C_{dense}]` of every row (a banded row is a combination of at most
    four unit vectors), so that the hot start's :math:`Y = H N_\mathcal A^\top` and each
    new :math:`H n_p` are gathered from :math:`K` instead of multiplied
    (:math:`O(nk)` instead of :math:`O(n^2 k)`). :math:`K` is skipped when the basis has
    more than ``GRAM_MAX`` vectors."""
    P = jax.lax.stop_gradient(qp.P)  # the solution's derivative comes from the QP's VJP
    L, ok, rho = _proximal_cholesky(P)
    n = qp.q.shape[0]
    dense = _dense_basis(qp.C, bands)
    parts = [jnp.linalg.norm(qp.A, axis=1)] if qp.A.shape[0] else []
    if bands is not None:
        parts.append(jnp.asarray(bands.norms(n)))
    parts += [jnp.linalg.norm(qp.C[0 if bands is None else bands.n_rows(n):], axis=1), jnp.ones(n, P.dtype)]
    norms = jnp.concatenate(parts)
    H = K = None
    if gram:
        H = _linalg.cho_solve(L, jnp.eye(n, dtype=P.dtype))
        H = 0.5 * (H + H.T)
        if n + qp.A.shape[0] + dense.shape[0] <= GRAM_MAX:
            D = jnp.concatenate([qp.A, dense])
            W = H @ D.T
            K = jnp.block([[H, W], [W.T, D @ W]])
    return Setup(L, ok, rho, jnp.where(norms > 0, norms, 1.0), dense, H, K)


def _dense_basis(C: jax.Array, bands: Bands | None) -> jax.Array:
    """The dense rows of the basis: the rows of ``C`` after the banded ones, or with a step
    scale (:class:`Bands`) each vertex row once, its coefficient on the scale zeroed."""
    if bands is None:
        return C
    n = C.shape[1]
    rest = C[bands.n_rows(n) + bands.n_trust(n):]
    if not bands.step_scale:
        return rest
    return rest[: rest.shape[0] // 2].at[:, -1].set(0.0)


class _Rows(NamedTuple):
    """All constraint rows of a QP, ``[A; C; I]``, with products that use their structure."""

    A: jax.Array
    C: jax.Array
    dense: jax.Array  # the dense rows of the basis (see _dense_basis)
    bands: Bands | None

    @property
    def sizes(self):
        return self.A.shape[0], self.C.shape[0], self.C.shape[1]

    def matvec(self, x):
        parts = [self.A @ x] if self.A.shape[0] else []
        if self.bands is not None:
            parts.append(self.bands.apply(x))
        if self.bands is not None and self.bands.step_scale:
            g = self.dense @ x
            shared = jnp.concatenate([x[:-1], x[:-1], g, g])
            parts.append(shared + self.C[self.bands.n_rows(x.shape[0]):, -1] * x[-1])
        elif self.dense.shape[0]:
            parts.append(self.dense @ x)
        parts.append(x)
        return jnp.concatenate(parts)

    def rmatvec(self, z):
        """:math:`[A; C; I]^\top z` (the transpose of :meth:`matvec`)."""
        x = jnp.zeros(self.C.shape[1], z.dtype)
        return jax.linear_transpose(self.matvec, x)(z)[0]

    def atoms(self, idx):
        """Rows ``idx`` as combinations of at most ``U`` vectors of the basis
        :math:`[I; A; C_{dense}]` (see :func:`setup`): ``(k, U)`` basis indices and weights."""
        n_eq, m, n = self.sizes
        orders = () if self.bands is None else self.bands.orders
        U = 1 if self.bands is None else self.bands.n_atoms
        t = jnp.arange(U)
        box = idx - n_eq - m
        cols = jnp.where(t[None, :] == 0, jnp.clip(box, 0, n - 1)[:, None], 0)
        coefs = jnp.where((t[None, :] == 0) & (box >= 0)[:, None], 1.0, 0.0)
        r = idx - n_eq  # row of C
        start = 0
        for order in orders:
            m_u, dt = self.bands.n_inputs, self.bands.dt
            size = (self.bands.n_samples(n) - order) * m_u
            inside = (r >= start) & (r < start + size)
            local = jnp.clip(r - start, 0, size - 1)
            c = ((local // m_u)[:, None] + t[None, :]) * m_u + (local % m_u)[:, None]
            w = np.array([(-1) ** (order - i) * math.comb(order, i) / dt**order if i <= order else 0.0
                          for i in range(U)])
            cols = jnp.where(inside[:, None], jnp.clip(c, 0, n - 1), cols)
            coefs = jnp.where(inside[:, None], jnp.asarray(w)[None, :], coefs)
            start += size
        if self.bands is not None and self.bands.step_scale:  # a unit or basis row, and c e_t
            rest, n_trust = r - start, self.bands.n_trust(n)
            trust, coupled = (rest >= 0) & (rest < n_trust), (rest >= 0) & (r < m)
            half = max((m - start - n_trust) // 2, 1)
            first = jnp.where(trust, rest % (n - 1), n + n_eq + (rest - n_trust) % half)
            c = self.C[jnp.clip(r, 0, m - 1), n - 1]
            pick = lambda a, b: jnp.where(t[None, :] == 0, a[:, None], jnp.where(t[None, :] == 1, b, 0))
            cols = jnp.where(coupled[:, None], pick(first, n - 1), cols)
            coefs = jnp.where(coupled[:, None], pick(jnp.ones_like(c), c[:, None]), coefs)
            start = m
        dense = ((idx < n_eq) | ((r >= start) & (r < m)))
        basis = jnp.where(idx < n_eq, n + idx, n + n_eq + r - start)
        cols = jnp.where(dense[:, None] & (t[None, :] == 0), basis[:, None], jnp.where(dense[:, None], 0, cols))
        coefs = jnp.where(dense[:, None], jnp.where(t[None, :] == 0, 1.0, 0.0), coefs)
        return cols.astype(jnp.int32), coefs.astype(self.C.dtype)

    def normals(self, idx, side, norms):
        """The signed normalised rows ``side · rows[idx] / norms[idx]``, zero where ``idx < 0``."""
        i = jnp.maximum(idx, 0)
        return jnp.where((idx >= 0)[:, None], (side / norms[i])[:, None] * self.gather(i), 0.0)

    def gather(self, idx):
        """Rows ``idx`` (``(k,)`` ints into ``[A; C; I]``) as a ``(k, n)`` array, built from
        their atoms: the full ``C`` (banded rows included) is never read."""
        n_eq, _, n = self.sizes
        cols, coefs = self.atoms(idx)
        unit = cols < n
        rows = jnp.zeros((idx.shape[0], n), self.C.dtype).at[
            jnp.arange(idx.shape[0])[:, None], jnp.where(unit, cols, n)].add(
            jnp.where(unit, coefs, 0.0), mode="drop")
        basis = cols[:, 0] - n  # an equality or basis row: its first atom, of weight 1
        for start, block in ((0, self.A), (n_eq, self.dense)):
            if block.shape[0]:
                inside = (basis >= start) & (basis < start + block.shape[0])
                rows = rows + jnp.where(inside[:, None], block[jnp.clip(basis - start, 0, block.shape[0] - 1)], 0.0)
        return rows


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


def _masked(S, used):
    both = used[:, None] & used[None, :]
    return jnp.where(both, S, 0.0) + jnp.diag(jnp.where(used, 0.0, 1.0))


# columns of H N^T solved at a time (a per-QP set-up): a cold start solves for the rows it
# starts with, not for every slot
CHUNK = 16


def _solve_leading(kept: Setup, N, count):
    r""":math:`(P + \rho I)^{-1} N^\top` ``(n, k)`` for rows ``N`` ``(k, n)`` that are zero
    after the first ``count``: two triangular solves for ``CHUNK`` columns at a time, up to
    ``count`` (the used slots lead), the other columns zero."""
    k, n = N.shape
    if k <= CHUNK:
        return kept.solve_P(N.T)
    chunks = -(-k // CHUNK)
    padded = jnp.zeros((chunks * CHUNK, n), N.dtype).at[:k].set(N)

    def solve_chunk(c):
        i, Y = c
        block = jax.lax.dynamic_slice_in_dim(padded, i * CHUNK, CHUNK)
        return i + 1, jax.lax.dynamic_update_slice_in_dim(Y, kept.solve_P(block.T), i * CHUNK, axis=1)

    init = (jnp.int32(0), jnp.zeros((n, chunks * CHUNK), N.dtype))
    _, Y = jax.lax.while_loop(lambda c: c[0] * CHUNK < count, solve_chunk, init)
    return Y[:, :k]


def _solve_rows(kept: Setup, rows: _Rows, idx, scale, N, count=None):
    """:math:`(P + \rho I)^{-1} N^\top` for the rows ``N = scale · rows[idx]``: gathered
    from the kept Gram matrix where there is one, else solved (only for the first
    ``count`` rows where the others are zero)."""
    if kept.gram is None:
        return kept.solve_P(N.T) if count is None else _solve_leading(kept, N, count)
    cols, coefs = rows.atoms(idx)
    n = N.shape[1]
    return jnp.einsum("nku,ku->nk", kept.gram[:n][:, cols], scale[:, None] * coefs)


def _gram_column(kept: Setup, rows: _Rows, idx, scale, p, scale_p):
    r""":math:`N H n_p` for the rows ``N = scale · rows[idx]`` and :math:`n_p` = ``scale_p ·
    rows[p]``, and :math:`n_p^\top H n_p`: ``U × U`` entries of the kept Gram matrix a row."""
    cols, coefs = rows.atoms(jnp.concatenate([jnp.maximum(idx, 0), p[None]]))
    w = jnp.concatenate([scale, scale_p[None]])[:, None] * coefs
    block = kept.gram[cols[:, :, None], cols[-1][None, None, :]]  # (k + 1, U, U)
    out = jnp.einsum("ku,kuv,v->k", w, block, w[-1])
    return out[:-1], out[-1]


def _factor(S, used):
    return _linalg.cholesky(_masked(S, used))


@jax.custom_batching.custom_vmap
def _forward_back(L, used, col):
    r""":math:`w = L^{-1}c` and :math:`r = L^{-\top}w = S^{-1}c` on the used slots (the
    leading ones; ``L`` is the identity on the others). One problem: LAPACK's triangular
    solves. A batch: substitution over the rows up to the most used slots of any member,
    every member at once (about as fast, in the case study's batched studies, as one
    LAPACK call a member: docs/engine.md)."""
    w = jnp.where(used, _linalg.solve_lower(L, jnp.where(used, col, 0.0)), 0.0)
    r = jnp.where(used, _linalg.solve_lower_t(L, w), 0.0)
    return w, r


@_forward_back.def_vmap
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


def _drop_slot(L, j, vectors):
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


def _keep_slots(L, keep, vectors):
    r"""Only the slots where ``keep`` holds stay, moved to the front in their order; the
    factor of their :math:`S` (a principal submatrix of :math:`LL^\top`) is computed afresh:
    :math:`O(k^3)` once, where many rows leave at once (a hot start from a QP whose inputs
    swung across the limits drops hundreds) instead of a rank-one update per leaving row.
    ``vectors``: ``(array, value for a freed slot)`` pairs, their rows moved alike."""
    order = jnp.argsort(~keep, stable=True)
    kept = keep[order]
    S = (L @ L.T)[order][:, order]
    moved = [jnp.where(kept.reshape(-1, *(1,) * (a.ndim - 1)), a[order], fill) for a, fill in vectors]
    return _factor(S, kept), moved


def _moved_where(move, pred, L, arg, vectors):
    """``move(L, arg, vectors)`` (:func:`_drop_slot` or :func:`_keep_slots`) where ``pred``
    holds (else everything unchanged), computed only then: under ``vmap``, when some member
    needs it (see :func:`_linalg.where_needed`)."""
    fills = tuple(fill for _, fill in vectors)

    def moved(working, arg):
        L, out = move(working[0], arg, list(zip(working[1:], fills)))
        return (L, *out)

    L, *out = _linalg.where_needed(moved)(pred, (L, *(a for a, _ in vectors)), arg)
    return L, out


def _schur_solve(L, used, rhs):
    """:math:`S^{-1}` rhs on the used slots (zero elsewhere), ``L`` from :func:`_factor`."""
    return _forward_back(L, used, rhs)[1]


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


def _set_from_multipliers(rows: _Rows, kept: Setup, warm_z, k):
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
        Y = _solve_rows(kept, rows, jnp.maximum(idx, 0), jnp.where(used, side / kept.norms[jnp.maximum(idx, 0)], 0.0),
                        NA, count=jnp.sum(used))
        S = NA @ Y  # (a 4-D gather of S from the Gram matrix cost 3.5 ms on the letter; this 1.4)
        return NA, WorkingSet(idx, side, jnp.diagonal(S), _factor(S, used), Y.T if kept.gram is None else None)

    NA, ws = build(idx, side, rows, kept)

    def independent(ws, NA, matrices, kept):  # (under vmap, batched data must come in as arguments)
        R, pivots = _linalg.qr_pivoted(NA.T)
        d = jnp.abs(jnp.diagonal(R))
        keep = jnp.zeros(k, bool).at[pivots].set(d > 1e-6 * jnp.max(d, initial=0.0)) & (ws.idx >= 0)
        order = jnp.argsort(~keep, stable=True)
        return build(jnp.where(keep[order], ws.idx[order], -1), ws.side[order], _Rows(*matrices, rows.bands), kept)[1]

    return _linalg.where_needed(independent)(~_well(ws.L, ws.s_diag), ws, NA, (rows.A, rows.C, rows.dense), kept)


def _well(L, s_diag):
    """Whether the factor ``L`` of :math:`S` is finite and its pivots are not negligible."""
    return jnp.all(jnp.isfinite(L)) & (jnp.min(jnp.diagonal(L)) ** 2 > 1e-13 * jnp.max(s_diag, initial=1.0))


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
    rows = _Rows(qp.A, qp.C, kept.dense, bands)
    if start is None:
        n = qp.q.shape[0]
        start = _set_from_multipliers(rows, kept, warm_z, slots(n, warm_z.shape[0], max_active))
    elif kept.gram is not None:
        start = start._replace(Y=None)  # products with the slots use the shared H
    elif start.Y is None:
        NA = rows.normals(start.idx, start.side, kept.norms)
        start = start._replace(Y=_solve_leading(kept, NA, jnp.sum(start.idx >= 0)).T)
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


def _solve_definite(qp: QP, kept: Setup, rows: _Rows, q: jax.Array, start: WorkingSet,
                    active: jax.Array, max_iter, *, rtol: float):
    """The dual active-set method for ``P + rho I`` (``kept``) and linear term ``q``, from
    the working set ``start``."""
    n_eq, m, n = qp.A.shape[0], qp.C.shape[0], qp.q.shape[0]
    m_total = n_eq + m + n
    dtype = qp.q.dtype
    norms = kept.norms
    lo = jnp.concatenate([qp.b, qp.l, qp.lb]) / norms
    hi = jnp.concatenate([qp.b, qp.u, qp.ub]) / norms
    x0 = -kept.solve_P(q)
    inverted = jnp.any(lo > hi)  # a row with l > u: no point satisfies it

    def bound_of(i, s):
        return jnp.where(s > 0, hi[i], -lo[i])

    # products with the slots' normals go through the rows (banded, shared by a batch):
    # the state holds no (k, n) array, which vmap would copy at every iteration
    def at_slots(g, idx, side):  # N_A v from the normalised row products g = C v / norms
        return jnp.where(idx >= 0, side * g[jnp.maximum(idx, 0)], 0.0)

    def normals_times(v, idx, side):  # N_A v
        return at_slots(rows.matvec(v) / norms, idx, side)

    def normals_t_times(w, idx, side):  # N_A^T w
        z = jnp.zeros(m_total, dtype).at[jnp.where(idx >= 0, idx, m_total)].add(
            side * w / norms[jnp.maximum(idx, 0)], mode="drop")
        return rows.rmatvec(z)

    # -- hot start: the working set, pruned until its multipliers are >= 0 ---------------
    idx, side, s_diag, L, Y = start
    k0 = idx.shape[0]
    idx = jnp.where(active, idx, -1)
    used = idx >= 0
    bound = bound_of(jnp.maximum(idx, 0), side)
    bad = used & ~jnp.isfinite(bound)  # a row whose bound went away leaves first
    rhs = normals_times(x0, idx, side) - jnp.where(used & ~bad, bound, 0.0)

    def prune(c):  # every row with a negative multiplier leaves, then the rest are solved again
        idx, side, s_diag, L, rhs, bad, Y, _, _ = c
        used = idx >= 0
        mu = _schur_solve(L, used, rhs)
        leave = used & (bad | (mu < 0))
        vectors = [(idx, -1), (side, 1.0), (s_diag, 0.0), (rhs, 0.0)] + ([] if Y is None else [(Y, 0.0)])
        L, (idx, side, s_diag, rhs, *Y) = _moved_where(_keep_slots, jnp.any(leave), L, used & ~leave, vectors)
        return idx, side, s_diag, L, rhs, jnp.zeros_like(bad), Y[0] if Y else None, mu, jnp.any(leave)

    idx, side, s_diag, L, _, _, Y, mu, _ = jax.lax.while_loop(
        lambda c: c[-1], prune, (idx, side, s_diag, L, rhs, bad, Y, jnp.zeros(k0, dtype), True))
    used = idx >= 0
    well = _well(L, s_diag)
    used &= well  # an ill-conditioned warm set: start cold
    L = jnp.where(well, L, jnp.eye(k0, dtype=dtype))
    mu = jnp.where(used, mu, 0.0)
    idx = jnp.where(used, idx, -1)

    def h_normals_t(w, idx, side, Y):  # H N_A^T w
        return w @ Y if Y is not None else kept.solve_P(normals_t_times(w, idx, side))

    x = x0 - h_normals_t(mu, idx, side, Y)
    in_set = jnp.zeros(m_total, bool).at[jnp.where(used, idx, m_total)].set(True, mode="drop")
    zero_n = jnp.zeros(n, dtype)
    state = _State(
        x=x, idx=idx, side=side, mu=mu, s_diag=s_diag, Y=Y, L=L, in_set=in_set,
        pend=jnp.int32(-1), pend_side=jnp.asarray(1.0, dtype), mu_p=jnp.asarray(0.0, dtype),
        y_p=zero_n, col_p=jnp.zeros(k0, dtype), d_p=jnp.asarray(1.0, dtype), it=jnp.int32(0),
        code=jnp.int32(jnp.where(kept.ok, jnp.where(inverted, INFEASIBLE, SOLVED), ERROR)),
        done=~active | ~kept.ok | inverted, full=jnp.asarray(False),
    )

    def body(st: _State) -> _State:
        used = st.idx >= 0
        # 1. a new violated row, if none is pending
        g = rows.matvec(st.x) / norms
        v_hi, v_lo = g - hi, lo - g
        scale = jnp.linalg.norm(st.x)
        tol = rtol * (scale + jnp.where(v_hi >= v_lo, jnp.abs(jnp.where(jnp.isfinite(hi), hi, 0.0)),
                                        jnp.abs(jnp.where(jnp.isfinite(lo), lo, 0.0))))
        viol = jnp.where(st.in_set, -jnp.inf, jnp.maximum(v_hi, v_lo) - tol)
        p = jnp.argmax(viol).astype(jnp.int32)
        new = st.pend < 0
        optimal = new & ~(viol[p] > 0)
        s_new = jnp.where(v_hi[p] >= v_lo[p], 1.0, -1.0)
        pend = jnp.where(new, p, st.pend)
        pend_side = jnp.where(new, s_new, st.pend_side)
        mu_p = jnp.where(new, 0.0, st.mu_p)
        n_new = rows.normals(p[None], s_new[None], norms)
        y_new = _solve_rows(kept, rows, p[None], (s_new / norms[p])[None], n_new)[:, 0]
        y_p = jnp.where(new, y_new, st.y_p)
        if st.Y is not None:  # N_A H n_new and n_new^T H n_new
            col_new, d_new = jnp.where(used, st.Y @ n_new[0], 0.0), jnp.dot(n_new[0], y_new)
        else:
            col_new, d_new = _gram_column(kept, rows, st.idx, jnp.where(used, st.side / norms[jnp.maximum(st.idx, 0)], 0.0),
                                          p, s_new / norms[p])
        col_p = jnp.where(new, col_new, st.col_p)
        d_p = jnp.where(new, d_new, st.d_p)
        # 2. one step towards it: dx = H (n_p - N_A^T r), n_p^T dx = d_p - col_p^T r
        w, r = _forward_back(st.L, used, col_p)
        dx = y_p - h_normals_t(r, st.idx, st.side, st.Y)
        theta = d_p - jnp.dot(w, w)  # = d_p - col_p^T r
        reach = theta > 1e-14 * jnp.maximum(d_p, 1e-300)
        v = pend_side * g[pend] - bound_of(pend, pend_side)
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
        # add p into the first free slot (one row of the factor: bordering),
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
        L, moved = _moved_where(_drop_slot, do_drop, L, j, rest)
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

    def running(st):
        return ~st.done & ~st.full

    def finish(st):
        """Re-solve the final active set and refine once with P itself."""
        used = st.idx >= 0
        L = st.L
        beta = jnp.where(used, bound_of(jnp.maximum(st.idx, 0), st.side), 0.0)
        mu = _schur_solve(L, used, normals_times(x0, st.idx, st.side) - beta)
        x = x0 - h_normals_t(mu, st.idx, st.side, st.Y)
        r1 = qp.P @ x + kept.rho * x + q + normals_t_times(mu, st.idx, st.side)
        r2 = jnp.where(used, normals_times(x, st.idx, st.side) - beta, 0.0)
        h_r1 = st.Y @ r1 if st.Y is not None else normals_times(kept.solve_P(r1), st.idx, st.side)
        dmu = _schur_solve(L, used, r2 - h_r1)
        x = x - kept.solve_P(r1 + normals_t_times(dmu, st.idx, st.side))
        mu = mu + dmu
        z = jnp.zeros(m_total, dtype).at[jnp.where(used, st.idx, m_total)].add(
            jnp.where(used, st.side * mu / norms[jnp.maximum(st.idx, 0)], 0.0), mode="drop")
        finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(z))
        code = jnp.where(st.full, SLOTS, jnp.where(finite & st.done, st.code, ERROR))
        return x, z, code, st.it, WorkingSet(st.idx, st.side, st.s_diag, L, st.Y)

    state = jax.lax.while_loop(running, body, state)
    x, z, code, iters, ws = finish(state)
    x = jnp.where(active, x, 0.0)
    z = jnp.where(active, z, 0.0)
    code = jnp.where(active, code, SOLVED)
    return x, z, code, iters, ws
