r"""A windowed-history MLP (Flax NNX) as a plant model, and its optax training loop.

The output at sample ``t`` sees the last ``window`` inputs, relative to the current one,
plus the current input itself (for position-dependent effects):

.. math::

    y(t) = u(t) + \mathrm{MLP}\big(u(t) - u(t-1), \dots, u(t) - u(t-W+1),\; u(t)\big)

(a residual on top of the input; ``u(t < 0) = u(0)``, the system at rest before the trial),
LeakyReLU hidden layers. An input change older than ``window`` samples cannot move the output.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from jaxilc._checks import as_array


def history_windows(u: jax.Array, window: int) -> jax.Array:
    """Features per sample ``(N, (window - 1 + 1) * m_u)``: lagged differences and ``u(t)``."""
    N = u.shape[0]
    padded = jnp.concatenate([jnp.repeat(u[:1], window - 1, axis=0), u])
    idx = jnp.arange(N)[:, None] + (window - 1) - jnp.arange(1, window)[None, :]  # t - l, l >= 1
    lagged = padded[idx]  # (N, window - 1, m_u)
    diffs = u[:, None, :] - lagged
    return jnp.concatenate([diffs.reshape(N, -1), u], axis=1)


class WindowedMLP(nnx.Module):
    """MLP over a window of input history; call it on a whole trajectory ``u (N, m_u)``.

    Args:
        window: samples of history (e.g. 80 = 200 ms at 400 Hz).
        n_inputs, n_outputs: axes of ``u`` and ``y``.
        hidden: widths of the hidden layers.
        input_scale, output_scale: fixed feature/residual scales (metres per unit), so the
            network works on numbers of order one.
        rngs: ``nnx.Rngs`` for the initial weights.
    """

    def __init__(self, window: int, n_inputs: int = 2, n_outputs: int = 2, *, hidden=(64, 64),
                 input_scale: float = 1e-3, output_scale: float = 1e-4, rngs: nnx.Rngs):
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be a positive int, got {window!r}")
        self.window = window
        self.input_scale = input_scale
        self.output_scale = output_scale
        sizes = [(window - 1) * n_inputs + n_inputs, *hidden, n_outputs]
        self.layers = nnx.List([nnx.Linear(a, b, rngs=rngs, param_dtype=jnp.float64)
                                for a, b in zip(sizes[:-1], sizes[1:])])

    def __call__(self, u: jax.Array) -> jax.Array:
        x = history_windows(u, self.window) / self.input_scale
        for layer in self.layers[:-1]:
            x = nnx.leaky_relu(layer(x))
        return u + self.output_scale * self.layers[-1](x)


def as_plant(model: nnx.Module) -> Callable[[jax.Array], jax.Array]:
    """A pure function ``u -> y`` from an NNX module (its state captured as a pytree)."""
    graphdef, state = nnx.split(model)
    return lambda u: nnx.merge(graphdef, state)(u)


class FitReport(NamedTuple):
    """Per-epoch training and validation losses (mean squared error, m²) and the best epoch."""

    train: np.ndarray
    validation: np.ndarray
    best_epoch: int


def fit(model: nnx.Module, train, validation, *, epochs: int = 200, learning_rate: float = 1e-3,
        batch_size: int = 16, patience: int = 20, seed: int = 0, progress: bool = False):
    """Train ``model`` (in place) on ``train = (u, y)`` with Adam on the mean squared error,
    keeping the parameters of the best validation epoch (early stopping after ``patience``
    epochs without improvement). Returns a :class:`FitReport`."""
    u_tr, y_tr = (as_array(a, f"train[{i}]", ndim=3) for i, a in enumerate(train))
    u_va, y_va = (as_array(a, f"validation[{i}]", ndim=3) for i, a in enumerate(validation))
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    def loss(p, u, y):
        pred = jax.vmap(lambda x: nnx.merge(graphdef, p, rest)(x))(u)
        return jnp.mean((pred - y) ** 2)

    tx = optax.adam(learning_rate)

    @jax.jit
    def update(p, opt, u, y):
        value, grads = jax.value_and_grad(loss)(p, u, y)
        updates, opt = tx.update(grads, opt, p)
        return optax.apply_updates(p, updates), opt, value

    val_loss = jax.jit(loss)
    opt = tx.init(params)
    rng = np.random.default_rng(seed)
    best, best_params, best_epoch, history = np.inf, params, 0, ([], [])
    count = u_tr.shape[0]
    for epoch in range(epochs):
        order = rng.permutation(count)
        losses = []
        for start in range(0, count, batch_size):
            idx = order[start:start + batch_size]
            params, opt, value = update(params, opt, u_tr[idx], y_tr[idx])
            losses.append(float(value))
        v = float(val_loss(params, u_va, y_va))
        history[0].append(np.mean(losses))
        history[1].append(v)
        if v < best:
            best, best_params, best_epoch = v, params, epoch
        if progress:
            print(f"\r  epoch {epoch + 1}/{epochs}  train {np.sqrt(history[0][-1]) * 1e6:8.2f} um"
                  f"  validation {np.sqrt(v) * 1e6:8.2f} um", end="", flush=True)
        if epoch - best_epoch >= patience:
            break
    if progress:
        print()
    nnx.update(model, best_params)
    return FitReport(np.array(history[0]), np.array(history[1]), best_epoch)
