r"""Step-size schedules: callables ``k -> η_k`` (optax-style), ``k = 1, 2, …``.

:func:`power_decay`, :func:`constant` and :func:`per_iteration` return ``equinox.Module`` pytrees whose parameters
are leaves, so a policy holding one can be vmapped over ``c`` or differentiated with respect
to ``η0`` whole. Any plain function ``k -> η`` (an optax schedule) works too; it is static
under :func:`jaxilc.run`'s jit.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxilc._checks import as_array, check_nonnegative, check_positive

Schedule = Callable[[jnp.ndarray], jnp.ndarray]


class PowerDecay(eqx.Module):
    r""":math:`\eta_k = \eta_0\, k^{-c}`; made by :func:`power_decay`."""

    eta0: jax.Array
    c: jax.Array

    def __call__(self, k):
        return self.eta0 * jnp.asarray(k, self.eta0.dtype) ** (-self.c)


class Constant(eqx.Module):
    r""":math:`\eta_k = \eta`; made by :func:`constant`."""

    eta: jax.Array

    def __call__(self, k):
        return self.eta * jnp.ones_like(jnp.asarray(k, self.eta.dtype))


class PerIteration(eqx.Module):
    r""":math:`\eta_k` = ``etas[k-1]`` for ``k = 1 … K``, ``etas[K-1]`` after; made by
    :func:`per_iteration`."""

    etas: jax.Array

    def __call__(self, k):
        i = jnp.clip(jnp.asarray(k, jnp.int32) - 1, 0, self.etas.shape[0] - 1)
        return self.etas[i]


def power_decay(eta0=1.0, c=0.5) -> PowerDecay:
    r"""The paper's diminishing step size :math:`\eta_k = \eta_0\, k^{-c}`, ``k = 1, 2, …``.

    ``eta0`` and ``c`` may be traced (``jax.vmap`` over ``c``, ``jax.grad`` w.r.t. both);
    concrete values are checked here, once: ``eta0 > 0``, ``c >= 0``.

    Examples:
        >>> float(power_decay(1.0, 0.5)(4))
        0.5
    """
    eta0 = as_array(eta0, "eta0", ndim=0)
    c = as_array(c, "c", ndim=0)
    check_positive(eta0, "eta0")
    check_nonnegative(c, "c")
    return PowerDecay(eta0, c)


def constant(eta) -> Constant:
    """A constant step size ``eta > 0``."""
    eta = as_array(eta, "step_size", ndim=0)
    check_positive(eta, "step_size")
    return Constant(eta)


def per_iteration(etas) -> PerIteration:
    r"""A free step size per iteration, :math:`\eta_1 … \eta_K` (``etas``, shape ``(K,)``,
    each ``> 0``); iterations after the ``K``-th keep :math:`\eta_K`. Its ``etas`` are one
    leaf, so :func:`jaxilc.tune` can learn the whole schedule.

    Examples:
        >>> [float(per_iteration([1.0, 0.5])(k)) for k in (1, 2, 3)]
        [1.0, 0.5, 0.5]
    """
    etas = as_array(etas, "etas", ndim=1)
    if etas.shape[0] == 0:
        raise ValueError("etas must hold at least one step size")
    check_positive(etas, "etas")
    return PerIteration(etas)


def as_schedule(step_size) -> Schedule:
    """A schedule from a callable (returned as is) or a constant positive float."""
    return step_size if callable(step_size) else constant(step_size)
