r"""Sweeps that survive a kill and scale out: configurations × realizations, in chunks on disk.

:func:`sweep` runs :func:`jaxilc.run` for every pair (configuration ``c``, realization ``r``).
A configuration sets any of: policy parameters (``params``: a name for each leaf a ``where``
picks), ``noise_std``, ``u0``, ``policy`` (e.g. one per model) and ``plant``. The pairs are
cut into chunks; each chunk is computed by vmapped calls of one jitted run of ``width``
members and written atomically to ``out/chunks/`` as soon as it is done. A rerun of the same
sweep skips the chunks on disk; when all are there, ``results.npz`` and ``summary.csv`` (one
row per configuration) are written.

Determinism: realization ``r`` uses the key ``split(key(seed), realizations)[r]`` for every
configuration (common random numbers, the same as :func:`jaxilc.study`), and every member is
computed in a call of exactly ``width`` members (the last call of a group is padded). XLA
rounds a vmapped program differently for different widths, so the width is part of the
sweep (width 1 runs each member unbatched, as ``study(width=1)``); the chunk size, the executor and the order in which chunks finish are not: they give
the same bits. Bits also depend on the jaxlib version, the CPU and the number of cores XLA
uses; each chunk records these, and :func:`load_sweep` warns when chunks differ in them.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._leaves import mark_leaves
from jaxilc._policy import Policy
from jaxilc._run import run_loop
from jaxilc._study import NOISE_STD
from jaxilc._sweep._executors import DaskExecutor, InProcess
from jaxilc._sweep._folder import SweepResult, assemble, finished_chunks, load_sweep, write_chunk
from jaxilc._sweep._plan import KEEP, OBJECT_KEYS, _Shared, _Task
from jaxilc._sweep._plan import plan as make_plan

__all__ = ["KEEP", "OBJECT_KEYS", "DaskExecutor", "InProcess", "SweepResult", "environment", "load_sweep", "run_chunk",
           "sweep"]


def sweep(
    policy: Policy,
    plant,
    u0,
    out,
    *,
    iterations: int,
    realizations: int,
    grid: dict | None = None,
    configs: list | None = None,
    params: dict | None = None,
    noise_std=NOISE_STD,
    seed: int = 0,
    width: int = 8,
    chunk_size: int | None = None,
    keep=KEEP,
    executor=None,
    progress: bool = True,
) -> SweepResult:
    r""":func:`jaxilc.run` for every configuration × ``realizations`` noise draws, in chunks
    written to ``out`` as they finish; a rerun continues where a killed one stopped.

    Args:
        policy, plant, u0: what a configuration does not set.
        out: the results folder (created; a folder of another sweep is refused).
        iterations, realizations: ``K`` and ``R`` of every run.
        grid: key → values; the configurations are every combination (the first key
            varies slowest). Numeric keys take a list or an array with a leading axis;
            ``"policy"``, ``"plant"`` and ``"u0"`` a dict name → object (or a list).
        configs: instead of ``grid``, a list of dicts key → value.
        params: name → ``where``, each picking one numeric leaf of the policy (as
            ``study``'s ``over``), e.g. ``{"c": lambda p: p.step_size.c}``. The keys of
            ``grid``/``configs`` are these names, ``"noise_std"``, ``"u0"``, ``"policy"``
            and ``"plant"``.
        noise_std, seed: the noise level (when not swept) and the seed of every
            realization's key.
        width: members per vmapped call (part of the sweep: see the module's note).
        chunk_size: members per chunk file, a multiple of ``width``; by default up to
            ``8·width``, small enough for four chunks per worker.
        keep: the :class:`ILCResult` fields to keep.
        executor: :class:`InProcess` (default) or :class:`DaskExecutor`; any object with
            ``check()``, ``workers`` and ``run(fn, shared, tasks)`` yielding
            ``(index, result)``.

    Example, the paper's c grid at three noise levels with 200 realizations each::

        res = sweep(policy, plant, u0, "sweep-c", iterations=20, realizations=200,
                    params={"c": lambda p: p.step_size.c},
                    grid={"noise_std": [1e-6, 5e-6, 1e-5], "c": [0.2, 0.4, 0.5, 0.6, 0.9]})
        res.summary.median[:, -1]        # per configuration, in the order of res.configs
    """
    plan = make_plan(policy, plant, u0, Path(out), iterations, realizations, grid, configs, params, noise_std, seed,
                     width, chunk_size, keep, executor)
    executor = plan.executor
    folder = plan.out
    done = finished_chunks(folder, plan)
    todo = [i for i in range(len(plan.chunks)) if i not in done]
    if progress and done:
        print(f"sweep: {len(done)} of {len(plan.chunks)} chunks already in {folder}; {len(todo)} to run")
    if todo:
        import tqdm

        shared = _Shared(plan.groups)
        tasks = [plan.tasks[i] for i in todo]
        bar = tqdm.tqdm(total=len(plan.chunks), initial=len(done), desc="sweep", unit="chunk",
                        disable=not progress)
        for j, result in executor.run(run_chunk, shared, tasks):
            write_chunk(folder, todo[j], plan, result)
            bar.update(1)
        bar.close()
    return assemble(folder)


def run_chunk(shared: _Shared, task: _Task) -> dict:
    """Compute one chunk (on whichever worker): the kept fields ``(n, …)`` and where."""
    g = shared.groups[task.group]
    n = task.keys.shape[0]
    mask = mark_leaves(g.policy, _picker(g.wheres), True, len(g.wheres)) if g.wheres else None
    outputs = []
    for start in range(0, n, g.width):
        take = np.minimum(np.arange(start, start + g.width), n - 1)  # the last call is padded
        # the members' values go in place of the leaves (as in study): the compiled program
        # depends on which leaves are batched, never on the `where` functions themselves
        policy = eqx.tree_at(_picker(g.wheres), g.policy, tuple(jnp.asarray(v[take]) for v in task.values)) \
            if g.wheres else g.policy
        u0 = g.u0 if task.u0 is None else task.u0[take]
        noise = g.noise_std if task.noise_std is None else task.noise_std[take]
        res = _members_jit(policy, mask, g.plant, u0, task.u0 is not None, noise, task.noise_std is not None,
                           g.noisy, g.iterations, task.keys[take])
        outputs.append({f: np.asarray(getattr(res, f)) for f in g.keep})
    kept = {f: np.concatenate([o[f] for o in outputs])[:n] for f in g.keep}
    return {"fields": kept, "env": environment()}


def _picker(wheres):
    return lambda p: tuple(w(p) for w in wheres)


def environment() -> dict:
    """What the bits of a computation depend on besides its inputs."""
    import jaxlib

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "machine": platform.machine(),
            "processor": platform.processor(), "cores": cores, "xla_flags": os.environ.get("XLA_FLAGS", "")}


@eqx.filter_jit
def _members_jit(policy, mask, plant, u0, u0_batched, noise_std, noise_batched, noisy, iterations, keys):
    def one(policy, u0, noise_std, key):
        return run_loop(policy, plant, u0, iterations, jax.random.wrap_key_data(key), noise_std, noisy)

    policy_axes = None if mask is None else jax.tree.map(lambda m: 0 if m else None, mask)
    axes = (policy_axes, 0 if u0_batched else None, 0 if noise_batched else None, 0)
    if keys.shape[0] == 1:  # width 1: unbatched, as study(width=1) (a vmap of one batches the solver's solves)
        if mask is not None:
            swept, rest = eqx.partition(policy, mask)
            policy = eqx.combine(jax.tree.map(lambda x: x[0], swept), rest)
        return jax.tree.map(lambda x: x[None], one(policy, u0[0] if u0_batched else u0,
                                                   noise_std[0] if noise_batched else noise_std, keys[0]))
    return eqx.filter_vmap(one, in_axes=axes)(policy, u0, noise_std, keys)
