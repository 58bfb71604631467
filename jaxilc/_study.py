r"""Batched Monte Carlo studies: many noise realizations × values of any policy parameter.

A study runs :func:`jaxilc.run` for every pair (swept value, realization ``r``) as one
``jax.vmap`` over keys and one over the values, of a single jitted run. Every value sees
the same noise realizations (common random numbers), so differences between values are not
noise between draws.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import numpy as np

from jaxilc._checks import as_array, check_int
from jaxilc._policy import Plant, Policy
from jaxilc._run import ILCResult, check_run, run_loop

NOISE_STD = 1e-6
"""Default measurement noise, m: white, per sample and axis. A precision stage's linear
encoder resolves nanometres; what does not repeat from trial to trial (floor vibration,
air, amplifier noise, servo jitter) is of the order of a micrometre."""


class RMSSummary(NamedTuple):
    """Statistics of the noise-free rms error over the realizations, each ``(P, K+1)``, m."""

    mean: np.ndarray
    std: np.ndarray
    median: np.ndarray
    q05: np.ndarray
    q95: np.ndarray


class StudyResult(NamedTuple):
    """``result`` fields have leading axes ``(P, R)``: swept value, realization. ``values``:
    the swept values (leading axis ``P``) as passed in ``over``; ``None`` without a sweep
    (``P = 1``)."""

    values: object
    result: ILCResult
    summary: RMSSummary


def summarize(rms) -> RMSSummary:
    """:class:`RMSSummary` of ``rms`` ``(P, R, K+1)`` over its realization axis."""
    rms = np.asarray(rms)
    q05, median, q95 = np.quantile(rms, [0.05, 0.5, 0.95], axis=1)
    return RMSSummary(rms.mean(axis=1), rms.std(axis=1), median, q05, q95)


def study(
    policy: Policy,
    plant: Plant,
    u0,
    *,
    iterations: int,
    realizations: int = 8,
    over=None,
    noise_std=NOISE_STD,
    seed: int = 0,
) -> StudyResult:
    r""":func:`jaxilc.run` of ``policy`` on ``plant`` for ``realizations`` noise draws (from
    ``seed``) and, with ``over = (where, values)``, for every value of a policy parameter:
    ``where(policy)`` picks the leaf (or a tuple of leaves) to sweep, ``values`` holds one
    value per member along its leading axis (a tuple of arrays for a tuple of leaves).
    Every swept value sees the same noise realizations (common random numbers).

    Example, the paper's sweep over the step-size exponent :math:`c` of
    :math:`\eta_k = \eta_0 k^{-c}`::

        policy = SQPILC(problem, model, step_size=power_decay(1.0, 0.5))
        res = study(policy, plant, u0, iterations=20, over=(lambda p: p.step_size.c, cs))

    The study is one jitted, doubly vmapped run: a new policy, problem or set of values of
    the same shapes and structure reuses its compilation.
    """
    check_int(realizations, "realizations")
    u0, noise_std, noisy = check_run(policy, plant, u0, iterations, noise_std)
    mask, values = None, None
    if over is not None:
        policy, mask, values = _sweep(policy, over)
    keys = jax.random.split(jax.random.key(seed), realizations)
    result = _study_jit(policy, mask, plant, u0, iterations, keys, noise_std, noisy)
    result = jax.tree_util.tree_map(np.asarray, result)
    return StudyResult(values, result, summarize(result.rms))


def _sweep(policy: Policy, over):
    """``(policy with the values in place, a bool pytree marking them, values)``."""
    if not (isinstance(over, tuple) and len(over) == 2 and callable(over[0])):
        raise ValueError("over must be a pair (where, values): where(policy) picks the swept leaves")
    where, values = over
    try:
        picked = where(policy)
    except Exception as err:
        raise ValueError(f"over: where(policy) failed: {err}") from err
    several = isinstance(picked, tuple)
    picked = picked if several else (picked,)
    values = tuple(values) if several else (values,)
    if len(values) != len(picked):
        raise ValueError(f"over: where picks {len(picked)} leaves but {len(values)} arrays of values are given")
    arrays = []
    for i, (leaf, v) in enumerate(zip(picked, values)):
        if not eqx.is_array(leaf):
            raise ValueError(f"over: where(policy) must pick numeric leaves, got {type(leaf).__name__} (leaf {i})")
        v = as_array(v, "over values")
        if v.ndim != leaf.ndim + 1 or v.shape[1:] != leaf.shape:
            raise ValueError(f"over: values for a leaf of shape {leaf.shape} need shape (P, *{leaf.shape}), "
                             f"got {v.shape}")
        arrays.append(v)
    sizes = {v.shape[0] for v in arrays}
    if len(sizes) != 1 or 0 in sizes:
        raise ValueError(f"over: every array of values needs the same positive leading size, got {sorted(sizes)}")
    replace = tuple(arrays) if several else arrays[0]
    marked = tuple(True for _ in arrays) if several else True
    swept = eqx.tree_at(where, policy, replace)
    mask = eqx.tree_at(where, jax.tree.map(lambda _: False, policy), marked)
    return swept, mask, (tuple(np.asarray(v) for v in arrays) if several else np.asarray(arrays[0]))


@eqx.filter_jit
def _study_jit(policy, mask, plant, u0, iterations, keys, noise_std, noisy):
    def over_keys(policy):
        def one(key):
            return run_loop(policy, plant, u0, iterations, key, noise_std, noisy)

        return jax.vmap(one)(keys)

    if mask is None:
        return jax.tree.map(lambda x: x[None], over_keys(policy))
    axes = jax.tree.map(lambda m: 0 if m else None, mask)
    return eqx.filter_vmap(over_keys, in_axes=(axes,))(policy)
