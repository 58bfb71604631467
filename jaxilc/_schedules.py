r"""Step-size schedules: plain callables ``k -> η_k`` (optax-style), ``k = 1, 2, …``."""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp

from jaxilc._checks import as_array, check_nonnegative, check_positive

Schedule = Callable[[jnp.ndarray], jnp.ndarray]


def power_decay(eta0=1.0, c=0.5) -> Schedule:
    r"""The paper's diminishing step size :math:`\eta_k = \eta_0\, k^{-c}`, ``k = 1, 2, …``.

    ``eta0`` and ``c`` may be traced (``jax.vmap`` over ``c``, ``jax.grad`` w.r.t. both);
    concrete values are checked here, once: ``eta0 > 0``, ``c >= 0``.

    >>> float(power_decay(1.0, 0.5)(4))
    0.5
    """
    eta0 = as_array(eta0, "eta0", ndim=0)
    c = as_array(c, "c", ndim=0)
    check_positive(eta0, "eta0")
    check_nonnegative(c, "c")

    def schedule(k):
        return eta0 * jnp.asarray(k, eta0.dtype) ** (-c)

    return schedule


def as_schedule(step_size) -> Schedule:
    """A schedule from a callable (returned as is) or a constant positive float."""
    if callable(step_size):
        return step_size
    eta = as_array(step_size, "step_size", ndim=0)
    check_positive(eta, "step_size")
    return lambda k: eta
