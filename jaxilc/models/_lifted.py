r"""Lifted linear models ``y = G u + c`` from a causal, time-invariant impulse response.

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


class LiftedLinear(NamedTuple):
    """``y = G u + c``: ``G`` ``(N·m, N·m_u)``, ``c`` ``(m,)``; call it like a plant."""

    G: jax.Array
    c: jax.Array

    def __call__(self, u: jax.Array) -> jax.Array:
        N = u.shape[0]
        return (self.G @ u.ravel()).reshape(N, -1) + self.c[None, :]


def _lagged(u: np.ndarray, lags: int) -> np.ndarray:
    """Regressors ``[u(t), u(t-1), …, u(t-L+1)]`` per sample, ``(count·N, L·m_u)``."""
    count, N, m_u = u.shape
    padded = np.concatenate([np.repeat(u[:, :1], lags - 1, axis=1), u], axis=1)
    cols = [padded[:, lags - 1 - l : lags - 1 - l + N] for l in range(lags)]
    return np.concatenate(cols, axis=2).reshape(count * N, lags * m_u)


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
    Phi = np.concatenate([_lagged(u, lags), np.ones((count * N, 1))], axis=1)
    A = Phi.T @ Phi
    A[np.diag_indices_from(A)] += ridge * np.trace(A) / A.shape[0]
    theta = np.linalg.solve(A, Phi.T @ y.reshape(count * N, m))
    H = theta[:-1].reshape(lags, m_u, m).transpose(0, 2, 1)  # H[l] is (m, m_u)
    G = np.zeros((N, m, N, m_u))
    for i in range(N):
        for l in range(min(lags, i + 1)):
            G[i, :, i - l] = H[l]
        G[i, :, 0] += H[i + 1 : lags].sum(axis=0)  # inputs before the start, held at u(0)
    return LiftedLinear(jnp.asarray(G.reshape(N * m, N * m_u)), jnp.asarray(theta[-1]))
