"""Seeded identification data for the stage: random band-limited references and responses."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._checks import check_int
from jaxilc.stage._simulator import DT, simulator

WORKSPACE_HALF = 0.01  # m, the stage's usable half-width on each axis


class Dataset(NamedTuple):
    """References ``u`` and measured tool-tip outputs ``y``, both ``(count, n, 2)`` metres."""

    u: jax.Array
    y: jax.Array


def random_references(key, count: int, n: int = 314, *, a_max: float = 3.0, f_max: float = 4.0):
    """``count`` random references ``(count, n, 2)``: sums of sinusoids below ``f_max`` Hz with
    random amplitudes and phases, starting at rest (a half-cosine ramp over the first 0.1 s),
    scaled so that the largest acceleration :math:`|\\partial^2 u|` is a random fraction of
    ``a_max`` (in [0.2, 1]), placed anywhere inside 95 % of the workspace."""
    check_int(count, "count")
    if not a_max > 0 or not f_max > 0:
        raise ValueError("a_max and f_max must be positive")
    k_f, k_a, k_p, k_s, k_c = jax.random.split(key, 5)
    n_tones = 6
    t = jnp.arange(n) * DT
    freqs = jax.random.uniform(k_f, (count, 2, n_tones), minval=0.3, maxval=f_max)
    amps = jax.random.uniform(k_a, (count, 2, n_tones)) / freqs  # roll off like 1/f
    phases = jax.random.uniform(k_p, (count, 2, n_tones), maxval=2 * jnp.pi)
    tt = t[None, None, None, :]
    waves = jnp.sum(amps[..., None] * jnp.sin(2 * jnp.pi * freqs[..., None] * tt + phases[..., None]), axis=2)
    waves = jnp.swapaxes(waves, 1, 2)  # (count, n, 2)
    ramp = 0.5 - 0.5 * jnp.cos(jnp.pi * jnp.clip(t / 0.1, 0.0, 1.0))
    shape = (waves - waves[:, :1]) * ramp[None, :, None]
    acc = jnp.max(jnp.abs(jnp.diff(shape, n=2, axis=1)) / DT**2, axis=(1, 2))
    target_acc = a_max * jax.random.uniform(k_s, (count,), minval=0.2, maxval=1.0)
    shape = shape * (target_acc / acc)[:, None, None]
    span = jnp.max(jnp.abs(shape), axis=(1, 2))
    shape = shape * jnp.minimum(1.0, 0.6 * WORKSPACE_HALF / span)[:, None, None]
    # a start that keeps the whole path inside 95 % of the workspace, uniform where it can be
    room = 0.95 * WORKSPACE_HALF
    lo, hi = -room - jnp.min(shape, axis=1, keepdims=True), room - jnp.max(shape, axis=1, keepdims=True)
    start = lo + (hi - lo) * jax.random.uniform(k_c, (count, 1, 2))
    return start + shape


def make_dataset(seed: int, count: int, n: int = 314, *, noise_std: float = 1e-6, params=None) -> Dataset:
    """References from :func:`random_references` and the simulator's outputs plus white
    measurement noise of ``noise_std`` metres, all from ``seed``."""
    k_ref, k_noise = jax.random.split(jax.random.key(seed))
    u = random_references(k_ref, count, n)
    y = jax.jit(jax.vmap(simulator(params)))(u)
    y = y + noise_std * jax.random.normal(k_noise, y.shape)
    return Dataset(u, y)


SPLITS = ("train", "validation", "test")


def split(name: str, seed: int = 0, size: int = 40, n: int = 314, **kwargs) -> Dataset:
    """One of the disjoint, seeded :data:`SPLITS` (``kwargs`` go to :func:`make_dataset`)."""
    return make_dataset(seed * len(SPLITS) + SPLITS.index(name), size, n, **kwargs)


def splits(seed: int = 0, sizes=(160, 40, 40), n: int = 314, **kwargs) -> dict[str, Dataset]:
    """Disjoint, seeded train / validation / test sets."""
    return {name: split(name, seed, size, n, **kwargs) for name, size in zip(SPLITS, sizes)}


def max_acceleration(u) -> np.ndarray:
    """Largest :math:`|\\partial^2 u|` of each trajectory, m/s²."""
    return np.max(np.abs(np.diff(np.asarray(u), n=2, axis=-2)) / DT**2, axis=(-2, -1))
