r"""Linear models from a causal, time-invariant impulse response, and their lifted form.

.. math::

    y(t) = c + \sum_{l=0}^{L-1} H_l\, u(t - l), \qquad u(t < 0) = u(0)

(the system at rest at its first input before the trial). Lifted over a trial of ``N``
samples this is ``vec y = G vec u + 1⊗c`` with ``G`` block lower-triangular (Toeplitz, plus
the pre-start sum folded into the first block column).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._checks import as_array


def _lagged(u, lags: int):
    """``[u(t), u(t-1), …, u(t-L+1)]`` per sample, ``(..., N, L, m_u)``, ``u(t<0) = u(0)``."""
    xp = jnp if isinstance(u, jax.Array) else np
    N = u.shape[-2]
    first = xp.repeat(u[..., :1, :], lags - 1, axis=-2)
    padded = xp.concatenate([first, u], axis=-2)
    idx = np.arange(N)[:, None] + (lags - 1) - np.arange(lags)[None, :]
    return padded[..., idx, :]


class LiftedLinear(NamedTuple):
    """``y(t) = c + Σ_l H_l u(t-l)``: ``H`` ``(L, m, m_u)``, ``c`` ``(m,)``.

    Call it like a plant on a trajectory ``u (N, m_u)`` of any length; :meth:`matrix` gives
    the lifted ``G`` for ``N`` samples.
    """

    H: jax.Array
    c: jax.Array

    def __call__(self, u: jax.Array) -> jax.Array:
        """``G vec u + 1⊗c``: the lifted product, exactly causal and linear. Under ``vmap``
        ``G`` does not depend on the member, so a batch is one matrix product (for 448
        trials at N = L = 314: 4 ms, where a per-trial ``(N, L)`` window of lagged inputs
        cost 250 ms)."""
        u = jnp.asarray(u)
        return (self.jacobian(u) @ u.ravel()).reshape(u.shape[0], -1) + self.c[None, :]

    def jacobian(self, u: jax.Array) -> jax.Array:
        """The lifted ``G`` ``(N·m, N·m_u)`` for a trial shaped like ``u`` (its values do not
        matter): pass it as ``jaxilc.SQPILC(..., jacobian=model.jacobian)``, far cheaper than
        ``jax.jacfwd`` through the convolution."""
        N = u.shape[0]
        H = jax.lax.optimization_barrier(self.H)  # keep XLA from folding G into a constant
        L, m, m_u = H.shape
        zeros = jnp.zeros((N + 1, m, m_u), H.dtype)
        lag = np.subtract.outer(np.arange(N), np.arange(N))
        blocks = jnp.concatenate([H, zeros])[np.where((lag >= 0) & (lag < L), lag, L)]  # (N, N, m, m_u)
        tail = jnp.concatenate([jnp.cumsum(H[::-1], axis=0)[::-1], zeros])  # tail[i] = Σ_{l≥i} H_l
        blocks = blocks.at[:, 0].add(tail[1 : N + 1])  # inputs before the start, held at u(0)
        return blocks.transpose(0, 2, 1, 3).reshape(N * m, N * m_u)

    def matrix(self, N: int) -> jax.Array:
        """The lifted ``G`` ``(N·m, N·m_u)`` of a trial of ``N`` samples."""
        return self.jacobian(jnp.zeros((N, self.H.shape[2])))


def fit_lifted_linear(u, y, lags: int | None = None, ridge: float = 1e-12) -> LiftedLinear:
    """Least-squares fit of the impulse response ``H_0 … H_{L-1}`` and offset ``c`` to
    trials ``u`` ``(count, N, m_u)`` → ``y`` ``(count, N, m)``; ``lags`` defaults to ``N``.
    ``ridge`` (relative to the regressors' scale) only guards against rank deficiency."""
    u = np.asarray(as_array(u, "u", ndim=3))
    y = np.asarray(as_array(y, "y", ndim=3))
    if u.shape[:2] != y.shape[:2]:
        raise ValueError(f"u {u.shape} and y {y.shape} need the same trials and samples")
    count, N, m_u = u.shape
    m = y.shape[2]
    lags = N if lags is None else int(lags)
    if not 1 <= lags <= N:
        raise ValueError(f"lags must be between 1 and N = {N}, got {lags}")
    Phi = np.concatenate([_lagged(u, lags).reshape(count * N, lags * m_u), np.ones((count * N, 1))], axis=1)
    A = Phi.T @ Phi
    A[np.diag_indices_from(A)] += ridge * np.trace(A) / A.shape[0]
    theta = np.linalg.solve(A, Phi.T @ y.reshape(count * N, m))
    H = theta[:-1].reshape(lags, m_u, m).transpose(0, 2, 1)  # H[l] is (m, m_u)
    return LiftedLinear(jnp.asarray(H), jnp.asarray(theta[-1]))
