r"""Batched Monte Carlo studies: many noise realizations × values of any policy parameter.

A study runs :func:`jaxilc.run` for every pair (swept value, realization ``r``) as one
``jax.vmap`` over the pairs, of a single jitted run. Every value sees
the same noise realizations (common random numbers), so differences between values are not
noise between draws.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._checks import as_array, check_int
from jaxilc._leaves import mark_leaves, pick_leaves
from jaxilc._policy import Plant, Policy
from jaxilc._run import ILCResult, check_run, progress_bar, run_loop, warn_rejected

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
    width: int | None = None,
    progress: bool = False,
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

    The study is one jitted run, vmapped over its ``P·R`` members: a new policy, problem
    or set of values of the same shapes and structure reuses its compilation.

    ``width`` (default: every member at once) runs the ``P·R`` members in chunks of
    that many, one chunk after another (a ``lax.scan`` over ``vmap``\ ped chunks; ``1``: one
    member at a time, unbatched), to bound the memory a large study holds at once. A
    batch's hot-started active-set loops run until its slowest member is done; the
    interior-point path runs member by member for the members that need it
    (docs/engine.md). Where ``width`` does not divide ``P·R`` the last chunk is filled with
    copies of the last member, whose work is discarded. Results agree with the batched study's up to rounding (XLA rounds a program
    differently for different batch widths, as in :func:`jaxilc.sweep`).

    ``progress``: show a bar of the ``P·R·iterations`` member-trials on stderr while the
    study computes (its first update comes after the compilation).
    """
    check_int(realizations, "realizations")
    if width is not None:
        check_int(width, "width")
    u0, noise_std, noisy = check_run(policy, plant, u0, iterations, noise_std)
    mask, values = None, None
    if over is not None:
        policy, mask, values = _sweep(policy, over)
    keys = jax.random.split(jax.random.key(seed), realizations)
    members = realizations * (1 if values is None else len(jax.tree.leaves(values)[0]))
    chunk = members if width is None else min(width, members)
    with progress_bar(progress, -(-members // chunk) * chunk * iterations, "study"):  # padded chunks count
        result = jax.block_until_ready(
            _study_jit(policy, mask, plant, u0, iterations, keys, noise_std, noisy, width, progress))
    result = jax.tree_util.tree_map(np.asarray, result)
    warn_rejected(result.status, "study")
    return StudyResult(values, result, summarize(result.rms))


def _sweep(policy: Policy, over):
    """``(policy with the values in place, a bool pytree marking them, values)``."""
    if not (isinstance(over, tuple) and len(over) == 2 and callable(over[0])):
        raise ValueError("over must be a pair (where, values): where(policy) picks the swept leaves")
    where, values = over
    picked, several = pick_leaves(policy, where, "over")
    values = tuple(values) if several else (values,)
    if len(values) != len(picked):
        raise ValueError(f"over: where picks {len(picked)} leaves but {len(values)} arrays of values are given")
    arrays = []
    for leaf, v in zip(picked, values):
        v = as_array(v, "over values")
        if v.ndim != leaf.ndim + 1 or v.shape[1:] != leaf.shape:
            raise ValueError(f"over: values for a leaf of shape {leaf.shape} need shape (P, *{leaf.shape}), "
                             f"got {v.shape}")
        arrays.append(v)
    sizes = {v.shape[0] for v in arrays}
    if len(sizes) != 1 or 0 in sizes:
        raise ValueError(f"over: every array of values needs the same positive leading size, got {sorted(sizes)}")
    replace = tuple(arrays) if several else arrays[0]
    swept = eqx.tree_at(where, policy, replace)
    mask = mark_leaves(policy, where, several, len(arrays))
    return swept, mask, (tuple(np.asarray(v) for v in arrays) if several else np.asarray(arrays[0]))


@eqx.filter_jit
def _study_jit(policy, mask, plant, u0, iterations, keys, noise_std, noisy, width, progress):
    """The study's ``P·R`` members as one flat batch (one ``vmap`` level, not one over the
    values and one over the keys: a nested ``vmap`` traces and compiles the solver's
    batching rules once per level), ``width`` at a time; leading axes ``(P, R)``."""
    swept, rest = (None, policy) if mask is None else eqx.partition(policy, mask)
    P = 1 if mask is None else jax.tree.leaves(swept)[0].shape[0]
    R = keys.shape[0]
    B = P * R if width is None else min(width, P * R)
    chunks = -(-P * R // B)
    member = jnp.minimum(jnp.arange(chunks * B), P * R - 1).reshape(chunks, B)  # padded with the last one
    members = (jax.tree.map(lambda x: x[member // R], swept), keys[member % R])

    def one(args):
        values, key = args
        return run_loop(eqx.combine(values, rest), plant, u0, iterations, key, noise_std, noisy, progress)

    def chunk(args):
        if B == 1:  # unbatched: no vmap of size one, whose batching rules differ
            return jax.tree.map(lambda x: x[None], one(jax.tree.map(lambda x: x[0], args)))
        return jax.vmap(one)(args)

    if chunks == 1:
        out = jax.tree.map(lambda x: x[None], chunk(jax.tree.map(lambda x: x[0], members)))
    else:
        _, out = jax.lax.scan(lambda _, args: (None, chunk(args)), None, members)
    return jax.tree.map(lambda x: x.reshape(chunks * B, *x.shape[2:])[: P * R].reshape(P, R, *x.shape[2:]), out)
