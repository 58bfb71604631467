"""The rows of a QP as the active-set method sees them: banded difference rows declared by
:class:`Bands`, the set-up a ``P`` and its rows fix (:func:`setup`), the rows as a basis of
unit vectors and dense rows (:class:`Rows`), and products of :math:`H = P^{-1}` with them."""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc import _linalg
from jaxilc._qp import QP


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
        """The most basis vectors a row combines (:meth:`Rows.atoms`)."""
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
    norms of the rows ``[A; C; I]``, the dense rows of the basis (:func:`dense_basis`) and, for a set-up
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
    dense = dense_basis(qp.C, bands)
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


def dense_basis(C: jax.Array, bands: Bands | None) -> jax.Array:
    """The dense rows of the basis: the rows of ``C`` after the banded ones, or with a step
    scale (:class:`Bands`) each vertex row once, its coefficient on the scale zeroed."""
    if bands is None:
        return C
    n = C.shape[1]
    rest = C[bands.n_rows(n) + bands.n_trust(n):]
    if not bands.step_scale:
        return rest
    return rest[: rest.shape[0] // 2].at[:, -1].set(0.0)


class Rows(NamedTuple):
    """All constraint rows of a QP, ``[A; C; I]``, with products that use their structure."""

    A: jax.Array
    C: jax.Array
    dense: jax.Array  # the dense rows of the basis (see dense_basis)
    bands: Bands | None

    @property
    def sizes(self):
        return self.A.shape[0], self.C.shape[0], self.C.shape[1]

    def matvec(self, x, dense_rows: bool = True):
        r""":math:`[A; C; I]\,x`; without ``dense_rows``, zero on the rows with a dense part
        (:meth:`dense_mask`), which are then not read."""
        product = (lambda M: M @ x) if dense_rows else (lambda M: jnp.zeros(M.shape[0], x.dtype))
        parts = [product(self.A)] if self.A.shape[0] else []
        if self.bands is not None:
            parts.append(self.bands.apply(x))
        if self.bands is not None and self.bands.step_scale:
            g = product(self.dense)
            shared = jnp.concatenate([x[:-1], x[:-1], g, g])
            parts.append(shared + self.C[self.bands.n_rows(x.shape[0]):, -1] * x[-1])
        elif self.dense.shape[0]:
            parts.append(product(self.dense))
        parts.append(x)
        g = jnp.concatenate(parts)
        return g if dense_rows else jnp.where(self.dense_mask(), 0.0, g)

    def dense_mask(self) -> np.ndarray:
        """Which rows of ``[A; C; I]`` have a dense part (static)."""
        n_eq, m, n = self.sizes
        start = 0 if self.bands is None else self.bands.n_rows(n) + self.bands.n_trust(n)
        return np.concatenate([np.ones(n_eq, bool), np.arange(m) >= start, np.zeros(n, bool)])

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


# columns of H N^T solved at a time (a per-QP set-up): a cold start solves for the rows it
# starts with, not for every slot
CHUNK = 16


def solve_leading(kept: Setup, N, count):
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


def solve_rows(kept: Setup, rows: Rows, idx, scale, N, count=None):
    """:math:`(P + \rho I)^{-1} N^\top` for the rows ``N = scale · rows[idx]``: gathered
    from the kept Gram matrix where there is one; with a kept ``H`` but no Gram matrix (a
    basis too large for it), fewer rows than ``n`` made of unit vectors (banded rows, the
    box) gather their few rows of ``H`` and only the dense rows are multiplied, when there
    is one among them; else solved (only for the first ``count`` rows where the others are zero)."""
    n = N.shape[1]
    cols, coefs = rows.atoms(idx)
    if kept.gram is not None:
        return jnp.einsum("nku,ku->nk", kept.gram[:n][:, cols], scale[:, None] * coefs)
    if kept.H is None or cols.size >= n:  # (for many rows the product reads less than the gathers)
        return kept.solve_P(N.T) if count is None else solve_leading(kept, N, count)
    dense = cols[:, 0] >= n  # a row with a dense part: its first atom is after the units (Rows.atoms)
    unit = (cols < n) & ~dense[:, None]
    gathered = jnp.einsum("kun,ku->nk", kept.H[jnp.where(unit, cols, 0)], jnp.where(unit, scale[:, None] * coefs, 0.0))
    return jax.lax.cond(jnp.any(dense), lambda: gathered + kept.H @ jnp.where(dense[:, None], N, 0.0).T,
                        lambda: gathered)


def gram_column(kept: Setup, rows: Rows, idx, scale, p, scale_p):
    r""":math:`N H n_p` for the rows ``N = scale · rows[idx]`` and :math:`n_p` = ``scale_p ·
    rows[p]``, and :math:`n_p^\top H n_p`: ``U × U`` entries of the kept Gram matrix a row."""
    cols, coefs = rows.atoms(jnp.concatenate([jnp.maximum(idx, 0), p[None]]))
    w = jnp.concatenate([scale, scale_p[None]])[:, None] * coefs
    block = kept.gram[cols[:, :, None], cols[-1][None, None, :]]  # (k + 1, U, U)
    out = jnp.einsum("ku,kuv,v->k", w, block, w[-1])
    return out[:-1], out[-1]
