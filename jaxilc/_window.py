r"""Models with a finite causal memory (a window): their Jacobian and the condensed
Hessian's :math:`F^\top Q F` at :math:`O(N W^2)` instead of :math:`O(N^3)`.

A model has window :math:`W` when its output at sample :math:`t` depends on its inputs at
samples :math:`t - W + 1, \dots, t` only (a :class:`jaxilc.models.WindowedMLP` with that
window, an FIR model). Its Jacobian :math:`F` (``(N·m, N·m_u)``, sample-major) is then
block lower-banded: :math:`F_{ts} = \partial y(t) / \partial u(s) = 0` unless
:math:`t - W < s \le t`.

- **Jacobian by compression.** Two input samples :math:`s_1, s_2` never share an output
  when :math:`|s_1 - s_2| \ge W`, so the columns of one colour :math:`s \bmod W` (one
  input axis) can be summed into one tangent: :math:`W m_u` forward passes
  (``jax.jvp``) give every entry of the band, where ``jax.jacfwd`` takes :math:`N m_u`.
  In reverse mode the rows are compressed alike (:math:`W m` passes of ``jax.vjp``).
- **The Gram matrix by blocks.** In blocks of :math:`B \ge W - 1` samples (at most 32 blocks),
  :math:`F` is block lower-bidiagonal (:math:`F_{ij} = 0` unless :math:`j \in \{i-1, i\}`),
  so :math:`P = F^\top Q F` (:math:`Q = I_N \otimes Q_a`, block diagonal) is block
  tridiagonal with

  .. math::

      P_{jj} = F_{jj}^\top Q F_{jj} + F_{j+1,j}^\top Q F_{j+1,j}, \qquad
      P_{j,j+1} = F_{j+1,j}^\top Q F_{j+1,j+1} = P_{j+1,j}^\top,

  about :math:`3 N B^2 m m_u^2` multiply-adds, where the dense product takes
  :math:`N^3 m m_u^2`; the dense product is kept where it is the cheaper one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def band_mask(n_samples: int, window: int) -> np.ndarray:
    """``(N, N)`` bool: ``t - window < s <= t`` (output sample ``t``, input sample ``s``)."""
    lag = np.subtract.outer(np.arange(n_samples), np.arange(n_samples))
    return (lag >= 0) & (lag < window)


def _seeds(n_samples: int, window: int, axes: int) -> np.ndarray:
    """``(window·axes, N, axes)``: per (colour, axis) the tangent that is 1 on that axis at
    every sample of that colour (``t mod window``)."""
    colour = np.arange(n_samples) % window
    same = colour[None, :, None] == np.arange(window)[:, None, None]  # (colour, t, 1)
    return (same[:, None] * np.eye(axes)[None, :, None, :]).reshape(window * axes, n_samples, axes)


def jacobian(model, u: jax.Array, mode: str, window: int) -> jax.Array:
    r""":math:`F = \partial\, \mathrm{vec}\, f(u) / \partial\, \mathrm{vec}\, u` of a model with
    window ``window``, from ``window·m_u`` JVPs (``mode="fwd"``) or ``window·m`` VJPs
    (``"rev"``) of compressed tangents; zero outside the band by construction."""
    N, m_u = u.shape
    W = min(window, N)
    colour = np.arange(N) % W
    mask = band_mask(N, W)[:, None, :, None]
    if mode == "fwd":
        outs = jax.vmap(lambda v: jax.jvp(model, (u,), (v,))[1])(jnp.asarray(_seeds(N, W, m_u), u.dtype))
        m = outs.shape[-1]
        G = outs.reshape(W, m_u, N, m).transpose(2, 3, 0, 1)  # [t, b, colour of s, a]
        return (G[:, :, colour, :] * mask).reshape(N * m, N * m_u)
    y, pullback = jax.vjp(model, u)
    m = y.shape[1]
    rows = jax.vmap(lambda w: pullback(w)[0])(jnp.asarray(_seeds(N, W, m), y.dtype))  # (W m, N, m_u)
    G = rows.reshape(W, m, N, m_u)  # [colour of t, b, s, a]
    return (G[colour] * mask).reshape(N * m, N * m_u)


MAX_BLOCKS = 32  # the block product is unrolled: a short window gets longer blocks, not more of them


def _block_size(n_samples: int, window: int) -> int:
    """Samples per block: at least ``window - 1`` (so that ``F`` is block bidiagonal), and
    at most :data:`MAX_BLOCKS` blocks."""
    return max(window - 1, -(-n_samples // MAX_BLOCKS), 1)


def _blocks_pay(n_samples: int, window: int) -> bool:
    B = _block_size(n_samples, window)
    return 3 * -(-n_samples // B) * B**3 < n_samples**3


def weighted(Qa: jax.Array, M: jax.Array) -> jax.Array:
    r""":math:`(2\, I \otimes Q_a) M` for rows ``M`` of whole samples (``m`` rows each),
    as a broadcast product: XLA fuses it into one pass over ``M`` (its dot for this shape
    is about three times slower on the CPU)."""
    m = Qa.shape[0]
    return (2.0 * jnp.sum(Qa[None, :, :, None] * M.reshape(M.shape[0] // m, 1, m, -1), axis=2)).reshape(M.shape)


def gram(F: jax.Array, Qa: jax.Array, n_samples: int, window: int | None) -> jax.Array:
    r""":math:`F^\top (2\, I_N \otimes Q_a) F`; with a ``window``, by the blocks of the
    module's docstring where they are cheaper (``F`` zero outside the band), reading each
    block of ``F`` once and writing the result once."""
    if window is None or not _blocks_pay(n_samples, window):
        return F.T @ weighted(Qa, F)
    N = n_samples
    m, m_u = F.shape[0] // N, F.shape[1] // N
    B = _block_size(N, window)
    edges = [*range(0, N, B), N]
    nb = len(edges) - 1
    width = [(edges[j + 1] - edges[j]) * m_u for j in range(nb)]

    def block(i, j):
        return F[edges[i] * m : edges[i + 1] * m, edges[j] * m_u : edges[j + 1] * m_u]

    D = [block(j, j) for j in range(nb)]
    S = [block(j + 1, j) for j in range(nb - 1)]  # F_{j+1,j}
    diag = [D[j].T @ weighted(Qa, D[j]) + (S[j].T @ weighted(Qa, S[j]) if j < nb - 1 else 0.0) for j in range(nb)]
    upper = [S[j].T @ weighted(Qa, D[j + 1]) for j in range(nb - 1)]  # P_{j,j+1}
    rows = []
    for j in range(nb):
        pieces = [jnp.zeros((width[j], sum(width[: max(j - 1, 0)])), F.dtype)]
        pieces += [upper[j - 1].T] if j else []
        pieces += [diag[j]] + ([upper[j]] if j < nb - 1 else [])
        pieces += [jnp.zeros((width[j], sum(width[j + 2 :])), F.dtype)]
        rows.append(jnp.concatenate(pieces, axis=1))
    return jnp.concatenate(rows, axis=0)


def check(F, n_samples: int, window: int) -> None:
    """Raise where the concrete ``F`` is not zero outside ``window``'s band."""
    N = n_samples
    m, m_u = F.shape[0] // N, F.shape[1] // N
    F4 = np.asarray(F).reshape(N, m, N, m_u)
    scale = float(np.max(np.abs(F4), initial=0.0))
    outside = float(np.max(np.abs(np.where(band_mask(N, window)[:, None, :, None], 0.0, F4)), initial=0.0))
    if outside > 1e-12 * scale:
        raise ValueError(f"window={window} but the Jacobian has entries up to {outside:.3g} (largest entry "
                         f"{scale:.3g}) outside it: an output depends on an input more than window - 1 samples "
                         "before it, or after it")


def check_compressed(model, u: jax.Array, mode: str, window: int) -> None:
    r"""Raise where one random JVP of ``model`` at the concrete ``u`` disagrees with
    :math:`F v` for the compressed Jacobian :math:`F` (a model whose memory is longer than
    ``window``: the compression then mixes columns). One compiled program."""

    @jax.jit
    def both(u, v):
        return jax.jvp(model, (u,), (v,))[1].ravel(), jacobian(model, u, mode, window) @ v.ravel()

    v = jax.random.normal(jax.random.key(0), u.shape, u.dtype)
    exact, banded = both(u, v)
    if isinstance(exact, jax.core.Tracer):  # a model that closes over traced values: nothing to look at
        return
    exact, banded = np.asarray(exact), np.asarray(banded)
    error, size = float(np.max(np.abs(exact - banded))), float(np.max(np.abs(exact)))
    if error > 1e-8 * max(size, 1e-300):
        raise ValueError(f"window={window} but the model's derivative along a random direction differs from the "
                         f"windowed Jacobian's by {error:.3g} (of {size:.3g}): its output depends on inputs more than "
                         "window - 1 samples before it (or after it)")
