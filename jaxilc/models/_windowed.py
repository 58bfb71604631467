r"""A windowed-history MLP (Flax NNX) as a plant model, and its optax training loop.

The MLP's output at sample ``t`` sees the last ``window`` inputs, relative to the current
one, plus the current input itself (for position-dependent effects), and is added to an
optional ``base`` model (e.g. the input itself, or a linear model):

.. math::

    y(t) = \mathrm{base}(u)(t) + \mathrm{MLP}\big(u(t) - u(t-1), \dots, u(t) - u(t-W+1),\; u(t)\big)

(``u(t < 0) = u(0)``, the system at rest before the trial), LeakyReLU hidden layers and a
linear path from the features to the output beside them (a shortcut: the network is
piecewise linear in its features, and its linear part starts at the least-squares fit,
see :func:`fit`). An input change older than ``window`` samples cannot move the MLP's term.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import tqdm
from flax import nnx

from jaxilc._checks import as_array, check_int


def history_windows(u: jax.Array, window: int) -> jax.Array:
    """Features per sample ``(N, (window - 1 + 1) * m_u)``: lagged differences and ``u(t)``."""
    N = u.shape[0]
    padded = jnp.concatenate([jnp.repeat(u[:1], window - 1, axis=0), u])
    idx = jnp.arange(N)[:, None] + (window - 1) - jnp.arange(1, window)[None, :]  # t - l, l >= 1
    lagged = padded[idx]  # (N, window - 1, m_u)
    diffs = u[:, None, :] - lagged
    return jnp.concatenate([diffs.reshape(N, -1), u], axis=1)


def _steps(features: jax.Array, window: int) -> jax.Array:
    """The window's per-sample steps ``u(t-l+1) - u(t-l)`` (l = 1 … W-1) and ``u(t)`` from
    :func:`history_windows`' features: the same information, each step a feature of its own
    (a velocity per lag), which a LeakyReLU layer can threshold one at a time."""
    m_u = features.shape[-1] // window
    diffs = features[..., : (window - 1) * m_u].reshape(*features.shape[:-1], window - 1, m_u)
    steps = jnp.diff(diffs, axis=-2, prepend=jnp.zeros_like(diffs[..., :1, :]))
    return jnp.concatenate([steps.reshape(*features.shape[:-1], -1), features[..., (window - 1) * m_u :]], axis=-1)


class WindowedMLP(nnx.Module):
    """MLP over a window of input history; call it on a whole trajectory ``u (N, m_u)``.

    Args:
        window: samples of history (e.g. 80 = 200 ms at 400 Hz).
        n_inputs, n_outputs: axes of ``u`` and ``y``.
        hidden: widths of the hidden layers.
        input_scale, output_scale: feature/residual scales (metres per unit), so the
            network works on numbers of order one; :func:`fit` replaces the feature scale
            by each feature's mean and standard deviation over the training data.
        rngs: ``nnx.Rngs`` for the initial weights.
    """

    def __init__(self, window: int, n_inputs: int = 2, n_outputs: int = 2, *, hidden=(64, 64),
                 input_scale: float = 1e-3, output_scale: float = 1e-4, rngs: nnx.Rngs):
        self.window = check_int(window, "window")
        self.input_scale = input_scale
        self.output_scale = output_scale
        n_features = (window - 1) * n_inputs + n_inputs
        sizes = [n_features, *hidden, n_outputs]
        self.feature_mean = nnx.Variable(jnp.zeros(n_features))
        self.feature_scale = nnx.Variable(jnp.full(n_features, input_scale))
        self.layers = nnx.List([nnx.Linear(a, b, rngs=rngs, param_dtype=jnp.float64)
                                for a, b in itertools.pairwise(sizes)])
        self.shortcut = nnx.Linear(n_features, n_outputs, use_bias=False, kernel_init=nnx.initializers.zeros,
                                   rngs=rngs, param_dtype=jnp.float64)

    def __call__(self, u: jax.Array) -> jax.Array:
        return self.head(history_windows(u, self.window))

    def head(self, features: jax.Array) -> jax.Array:
        """The MLP on features from :func:`history_windows` (one sample or a batch)."""
        lead = (1,) * (features.ndim - 1)
        x = (_steps(features, self.window) - self.feature_mean[...].reshape(*lead, -1)) / self.feature_scale[...].reshape(*lead, -1)
        z = x
        for layer in self.layers[:-1]:
            z = nnx.leaky_relu(layer(z))
        return self.output_scale * (self.layers[-1](z) + self.shortcut(x))


def _with_base(fn, base):
    return fn if base is None else (lambda u: base(u) + fn(u))


def as_plant(model: nnx.Module, base: Callable[[jax.Array], jax.Array] | None = None):
    """A pure function ``u -> base(u) + model(u)`` (``base`` absent: ``model(u)``) from an
    NNX module, its state captured as a pytree: ``jaxilc.SQPILC(problem, as_plant(m))``."""
    graphdef, state = nnx.split(model)
    return _with_base(lambda u: nnx.merge(graphdef, state)(u), base)


def windowed_jacobian(model: WindowedMLP, base: Callable[[jax.Array], jax.Array] | None = None,
                      base_jacobian: Callable[[jax.Array], jax.Array] | None = None):
    r"""The exact Jacobian of ``as_plant(model, base)`` as a function ``u -> F``
    ``(N·m, N·m_u)``, built from the MLP's per-sample derivatives with respect to its own
    window instead of ``N·m_u`` forward passes over the whole trajectory:

    .. math::

        \frac{\partial y(t)}{\partial u(t)} = A_0(t) + \sum_{l \ge 1} A_l(t), \qquad
        \frac{\partial y(t)}{\partial u(\max(t - l, 0))} \mathrel{-}= A_l(t)

    with :math:`A_l(t)` the derivative of the MLP's output at ``t`` by its feature
    :math:`u(t) - u(t - l)` (:math:`A_0`: by :math:`u(t)`). Pass it to
    :class:`jaxilc.SQPILC` as ``jacobian=``. ``base`` is differentiated by ``base_jacobian``
    (``u -> (N·m, N·m_u)``, e.g. :meth:`LiftedLinear.jacobian`) or else ``jax.jacfwd``.
    """
    graphdef, state = nnx.split(model)
    W = model.window

    def jacobian(u):
        N, m_u = u.shape
        mlp = nnx.merge(graphdef, state)
        A = jax.vmap(jax.jacrev(mlp.head))(history_windows(u, W))  # (N, m, W * m_u)
        m = A.shape[1]
        A_lag = A[:, :, : (W - 1) * m_u].reshape(N, m, W - 1, m_u).transpose(0, 2, 1, 3)
        A_now = A[:, :, (W - 1) * m_u :] + A_lag.sum(axis=1)
        # J[t, s] = -A_lag[t, t - s] for 1 <= t - s < W, plus A_now[t] at s = t, and at s = 0
        # the lags that reach before the trial (u(t - l < 0) = u(0)): one gather, no scatter
        t, s = np.arange(N)[:, None], np.arange(N)[None, :]
        lag = t - s
        A_pad = jnp.concatenate([jnp.zeros_like(A_lag[:, :1]), A_lag], axis=1)  # index = lag
        reach_before = jnp.asarray(np.arange(W)[None, :] > np.arange(N)[:, None], A.dtype)  # lag l > t
        clamped = jnp.sum(reach_before[:, :, None, None] * A_pad, axis=1)  # (N, m, m_u)
        inside = ((lag >= 1) & (lag < W))[:, :, None, None]
        J = (jnp.where(inside, -A_pad[t, np.clip(lag, 0, W - 1)], 0.0)
             + jnp.where((lag == 0)[:, :, None, None], A_now[:, None], 0.0)
             - jnp.where((s == 0)[:, :, None, None], clamped[:, None], 0.0))
        J = J.transpose(0, 2, 1, 3).reshape(N * m, N * m_u)
        if base_jacobian is not None:
            J = J + base_jacobian(u)
        elif base is not None:
            J = J + jax.jacfwd(base)(u).reshape(N * m, N * m_u)
        return J

    return jacobian


class FitReport(NamedTuple):
    """Per-epoch training and validation losses (mean squared error, m²) and the best epoch."""

    train: np.ndarray
    validation: np.ndarray
    best_epoch: int


def fit(model: nnx.Module, train, validation, *, base=None, epochs: int = 200,
        learning_rate: float = 1e-3, batch_size: int = 16, patience: int = 20, seed: int = 0,
        normalize: bool = True, progress: bool = False):
    """Train ``model`` (in place) so that ``as_plant(model, base)`` fits ``train = (u, y)``:
    Adam on the mean squared error, keeping the parameters of the best validation epoch
    (early stopping after ``patience`` epochs without improvement). With ``normalize`` a
    :class:`WindowedMLP`'s features are first standardised over the training inputs and its
    linear shortcut set to the least-squares fit of the training targets (ridge 1e-8 of the
    features' scale), so Adam starts from the best linear window model and learns what it
    leaves.
    ``learning_rate`` is a
    number or an optax schedule; ``progress`` shows a progress bar. Returns a
    :class:`FitReport`."""
    u_tr, y_tr = (as_array(a, f"train[{i}]", ndim=3) for i, a in enumerate(train))
    u_va, y_va = (as_array(a, f"validation[{i}]", ndim=3) for i, a in enumerate(validation))
    if normalize and isinstance(model, WindowedMLP):
        feats = jax.vmap(lambda x: _steps(history_windows(x, model.window), model.window))(u_tr)
        feats = feats.reshape(-1, model.feature_mean.shape[0])
        model.feature_mean[...] = jnp.mean(feats, axis=0)
        model.feature_scale[...] = jnp.maximum(jnp.std(feats, axis=0), 1e-9)
    if base is not None:  # fixed: fit the MLP to what the base leaves over
        y_tr, y_va = y_tr - jax.vmap(base)(u_tr), y_va - jax.vmap(base)(u_va)
    if normalize and isinstance(model, WindowedMLP):
        x = (np.asarray(feats) - np.asarray(model.feature_mean[...])) / np.asarray(model.feature_scale[...])
        target = np.asarray(y_tr).reshape(len(x), -1) / model.output_scale
        mean = target.mean(axis=0)
        gram = x.T @ x
        gram[np.diag_indices_from(gram)] += 1e-8 * np.trace(gram) / len(gram)
        model.shortcut.kernel[...] = jnp.asarray(np.linalg.solve(gram, x.T @ (target - mean)))
        model.layers[-1].bias[...] = jnp.asarray(mean)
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
    bar = tqdm.trange(epochs, desc="  training", unit="epoch", disable=not progress, leave=True)
    for epoch in bar:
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
        bar.set_postfix_str(f"train {np.sqrt(history[0][-1]) * 1e6:.2f} um, validation {np.sqrt(v) * 1e6:.2f} um")
        if epoch - best_epoch >= patience:
            break
    bar.close()
    nnx.update(model, best_params)
    return FitReport(np.array(history[0]), np.array(history[1]), best_epoch)
