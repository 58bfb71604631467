r"""Batched Monte Carlo studies: many noise realizations × step-size exponents in one call.

A study runs :func:`jaxilc.run` for every pair (realization ``r``, exponent ``c``) with the
step size :math:`\eta_k = \eta_0 k^{-c}` as one ``jax.vmap`` over keys and one over ``c``
of a single jitted run. Every ``c`` sees the same noise realizations (common random
numbers), so differences between ``c`` values are not noise between draws.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._checks import as_array, check_nonnegative, check_positive
from jaxilc._policy import SQPILC, Plant
from jaxilc._problem import TrackingProblem
from jaxilc._run import ILCResult, run
from jaxilc._schedules import power_decay

NOISE_STD = 1e-6
"""Default measurement noise, m: white, per sample and axis. A precision stage's linear
encoder resolves nanometres; what does not repeat from trial to trial (floor vibration,
air, amplifier noise, servo jitter) is of the order of a micrometre."""


class RMSSummary(NamedTuple):
    """Statistics of the noise-free rms error over the realizations, each ``(C, K+1)``, m."""

    mean: np.ndarray
    std: np.ndarray
    median: np.ndarray
    q05: np.ndarray
    q95: np.ndarray


class StudyResult(NamedTuple):
    """``result`` fields have leading axes ``(C, R)``: exponent, realization."""

    c: np.ndarray
    result: ILCResult
    summary: RMSSummary


def summarize(rms) -> RMSSummary:
    """:class:`RMSSummary` of ``rms`` ``(C, R, K+1)`` over its realization axis."""
    rms = np.asarray(rms)
    q05, median, q95 = np.quantile(rms, [0.05, 0.5, 0.95], axis=1)
    return RMSSummary(rms.mean(axis=1), rms.std(axis=1), median, q05, q95)


def study(
    problem: TrackingProblem,
    truth: Plant,
    model: Plant,
    u0,
    *,
    iterations: int,
    realizations: int = 8,
    c=0.5,
    eta0: float = 1.0,
    noise_std: float = NOISE_STD,
    seed: int = 0,
    **policy_options,
) -> StudyResult:
    """SQP-ILC on ``truth`` with ``model``'s derivatives, for ``realizations`` noise draws
    (from ``seed``) and each exponent in ``c`` (a scalar or a 1-D array), ``iterations``
    steps each. ``policy_options`` go to :class:`SQPILC` (``hessian``, ``solver``, ``tol``,
    ``formulation``, ``jacobian``). Returns the stacked :class:`ILCResult` and its summary.
    """
    if isinstance(realizations, bool) or not isinstance(realizations, int) or realizations < 1:
        raise ValueError(f"realizations must be a positive int, got {realizations!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations must be a positive int, got {iterations!r}")
    if "step_size" in policy_options:
        raise ValueError("a study sets the step size from eta0 and c; do not pass step_size")
    cs = as_array(c, "c", ndim=(0, 1)).reshape(-1)
    if cs.size == 0:
        raise ValueError("c must hold at least one exponent")
    check_nonnegative(cs, "c")
    check_positive(as_array(eta0, "eta0", ndim=0), "eta0")
    check_nonnegative(as_array(noise_std, "noise_std", ndim=0), "noise_std")
    # one construction outside the vmap checks problem, model and options with clear errors
    SQPILC(problem, model, step_size=power_decay(eta0, float(cs[0])), **policy_options)
    u0 = as_array(u0, "u0", ndim=2)
    options = tuple(sorted(policy_options.items()))
    try:
        batched = _batched(problem, truth, model, iterations, options)
    except TypeError:  # an unhashable option: compile for this call alone
        batched = _batched.__wrapped__(problem, truth, model, iterations, options)
    keys = jax.random.split(jax.random.key(seed), realizations)
    result = batched(u0, keys, jnp.asarray(cs), jnp.asarray(eta0, jnp.float64), jnp.asarray(noise_std, jnp.float64))
    result = jax.tree_util.tree_map(np.asarray, result)
    return StudyResult(np.asarray(cs), result, summarize(result.rms))


@functools.lru_cache(maxsize=16)
def _batched(problem, truth, model, iterations, options):
    """One jitted, doubly vmapped run per (problem, plants, K, options): studies that differ
    only in ``u0``, seed, ``c``, ``eta0`` or noise reuse its compilation."""

    def one(u0, key, exponent, eta0, noise_std):
        policy = SQPILC(problem, model, step_size=power_decay(eta0, exponent), **dict(options))
        return run(policy, truth, u0, iterations, key=key, noise_std=noise_std)

    over_keys = jax.vmap(one, in_axes=(None, 0, None, None, None))
    return jax.jit(jax.vmap(over_keys, in_axes=(None, None, 0, None, None)))
