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

import csv
import hashlib
import itertools
import json
import os
import platform
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._checks import as_array, check_int
from jaxilc._files import atomic_savez, atomic_write, check_writable_folder
from jaxilc._leaves import mark_leaves, pick_leaves
from jaxilc._persist import digest
from jaxilc._policy import Policy
from jaxilc._run import ILCResult, check_run, run_loop
from jaxilc._study import NOISE_STD, RMSSummary, summarize

SWEEP_FORMAT = "jaxilc-sweep"
SWEEP_VERSION = 1
OBJECT_KEYS = ("policy", "plant", "u0")
"""Configuration keys whose values are objects (named in a dict, or numbered in a list)."""
FIELDS = ILCResult._fields
KEEP = ("rms", "step_norm", "eta", "status", "qp_iterations")
"""The result fields a sweep keeps by default: the ``(K+1,)`` and ``(K,)`` ones (``u``, ``y``
and ``p`` are ``(K+1, N, ·)`` per member: ask for them with ``keep``)."""
MANIFEST = "manifest.json"
CHUNKS = "chunks"
RESULTS = "results.npz"
SUMMARY = "summary.csv"


class SweepResult(NamedTuple):
    """A finished sweep. ``configs``: one dict per configuration, swept key → label (a number,
    or the name of a policy, plant or initial input); ``result``: dict field → array with
    leading axes ``(C, R)`` (configuration, realization), the fields of ``keep``;
    ``summary``: :class:`RMSSummary` of the rms, each ``(C, K+1)`` (``None`` when ``rms`` is
    not kept); ``folder``: where it lies."""

    configs: list
    result: dict
    summary: RMSSummary
    folder: Path


class InProcess:
    """The default executor: every chunk in this process, one after the other."""

    workers = 1

    def check(self) -> None:
        """Nothing to reach."""

    def run(self, fn, shared, tasks):
        """``(index, fn(shared, task))`` for each task, in order."""
        for i, task in enumerate(tasks):
            yield i, fn(shared, task)


class DaskExecutor:
    """Chunks on a Dask cluster: ``client`` is a ``dask.distributed.Client`` or a scheduler
    address (``"tcp://host:8786"``). The shared part of the sweep (policies, plants) is sent
    to every worker once; chunks go out as workers free up and come back in any order.

    Run one worker per machine with one thread (``dask worker ADDRESS --nthreads 1``, or
    ``LocalCluster(n_workers=1, threads_per_worker=1)``): XLA already uses all of a
    process's cores for one chunk, and several chunks at once in one process contend for
    them. Workers need jaxilc and the code of the plants and models (import them from an
    installed package, or let cloudpickle carry functions defined in the driver)."""

    def __init__(self, client, timeout: float = 10.0):
        self._client, self._timeout = client, timeout
        self.workers = 1

    def check(self) -> None:
        """Connect (for an address) and count the workers; ``ValueError`` if unreachable."""
        try:
            from dask.distributed import Client
        except ImportError as err:
            raise ValueError("executor: DaskExecutor needs dask.distributed (pip install 'dask[distributed]')") from err
        if isinstance(self._client, str):
            try:
                self._client = Client(self._client, timeout=self._timeout)
            except (OSError, TimeoutError) as err:
                raise ValueError(f"executor: cannot reach the Dask scheduler at {self._client}: {err}") from err
        if not isinstance(self._client, Client) or self._client.status != "running":
            raise ValueError("executor: DaskExecutor needs a running dask.distributed.Client or an address")
        try:
            try:
                workers = self._client.scheduler_info(n_workers=-1)["workers"]
            except TypeError:  # dask.distributed before 2025 lists every worker anyway
                workers = self._client.scheduler_info()["workers"]
        except (OSError, TimeoutError) as err:
            raise ValueError(f"executor: the Dask scheduler does not answer: {err}") from err
        if not workers:
            raise ValueError("executor: the Dask cluster has no workers")
        threads = {w.get("nthreads", 1) for w in workers.values()}
        if max(threads) > 1:
            warnings.warn(f"executor: Dask workers with {max(threads)} threads run chunks at once, which contend "
                          "for XLA's threads: one thread per worker keeps the cores busy", stacklevel=3)
        self.workers = len(workers)

    def run(self, fn, shared, tasks):
        """``(index, result)`` as chunks finish, in any order."""
        from dask.distributed import as_completed

        shared = self._client.scatter(shared, broadcast=True, hash=False)
        futures = {self._client.submit(fn, shared, task, pure=False): i for i, task in enumerate(tasks)}
        try:
            for future in as_completed(futures):
                yield futures[future], future.result()
        finally:  # a failed chunk or an interrupted driver: stop the rest
            self._client.cancel(list(futures))


class _Group(NamedTuple):
    """What every chunk of one (policy, plant) pair shares."""

    policy: Policy
    wheres: tuple
    plant: object
    u0: object  # the shared u0, or None when it is swept
    noise_std: object  # the shared noise, or None when it is swept
    noisy: bool
    iterations: int
    width: int
    keep: tuple


class _Task(NamedTuple):
    group: int
    values: tuple  # per swept leaf, (n, *leaf.shape)
    u0: object  # (n, N, m_u) or None
    noise_std: object  # (n,) or None
    keys: np.ndarray  # (n, 2) key data


class _Shared:
    """The groups, in one object (Dask scatters a tuple element by element)."""

    def __init__(self, groups):
        self.groups = groups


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
    plan = _plan(policy, plant, u0, Path(out), iterations, realizations, grid, configs, params, noise_std, seed,
                 width, chunk_size, keep, executor)
    executor = plan["executor"]
    folder = plan["out"]
    done = _finished_chunks(folder, plan)
    todo = [i for i in range(len(plan["chunks"])) if i not in done]
    if progress and done:
        print(f"sweep: {len(done)} of {len(plan['chunks'])} chunks already in {folder}; {len(todo)} to run")
    if todo:
        import tqdm

        shared = _Shared(plan["groups"])
        tasks = [plan["tasks"][i] for i in todo]
        bar = tqdm.tqdm(total=len(plan["chunks"]), initial=len(done), desc="sweep", unit="chunk",
                        disable=not progress)
        for j, result in executor.run(run_chunk, shared, tasks):
            _write_chunk(folder, todo[j], plan, result)
            bar.update(1)
        bar.close()
    return _assemble(folder)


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


# -- the plan: every check before any work --------------------------------------------------

def _plan(policy, plant, u0, out, iterations, realizations, grid, configs, params, noise_std, seed, width,
          chunk_size, keep, executor):
    check_int(realizations, "realizations")
    check_int(width, "width")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an int, got {seed!r}")
    keep = tuple(keep) if not isinstance(keep, str) else (keep,)
    unknown = [f for f in keep if f not in FIELDS]
    if unknown or not keep or len(set(keep)) != len(keep):
        raise ValueError(f"keep must name distinct fields of ILCResult {FIELDS}, got {keep}")
    params = {} if params is None else params
    if not isinstance(params, dict) or not all(callable(w) for w in params.values()):
        raise ValueError("params must be a dict name -> where(policy), each picking one numeric leaf")
    clash = [name for name in params if name in (*OBJECT_KEYS, "noise_std")]
    if clash:
        raise ValueError(f"params: {clash} are configuration keys of their own; give the parameter another name")
    rows = _configurations(grid, configs, params)
    swept = list(dict.fromkeys(k for row in rows for k in row))
    executor = InProcess() if executor is None else executor
    if not all(hasattr(executor, a) for a in ("check", "run")):
        raise ValueError("executor must be InProcess(), DaskExecutor(client) or an object with check() and run()")

    # resolve every configuration and check it
    choices = {key: [] for key in OBJECT_KEYS}  # distinct objects, in order of first use
    resolved = []
    for i, row in enumerate(rows):
        where = f"configuration {i}"
        p = row.get("policy", (None, policy))[1]
        f = row.get("plant", (None, plant))[1]
        u = row.get("u0", (None, u0))[1]
        noise = row.get("noise_std", (None, noise_std))[1]
        if not isinstance(p, Policy):
            raise ValueError(f"{where}: policy must be a jaxilc Policy, got {type(p).__name__}")
        try:
            u, noise, _ = check_run(p, f, u, iterations, noise)
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from err
        leaves = []
        for name, w in params.items():
            picked, several = pick_leaves(p, w, f"params[{name!r}]")
            if several:
                raise ValueError(f"params[{name!r}]: where must pick one leaf, not a tuple")
            leaf = picked[0]
            value = row[name][1] if name in row else leaf
            value = as_array(value, f"{where}: {name}", allow_inf=True)
            if value.shape != leaf.shape:
                raise ValueError(f"{where}: {name} must have the shape of the leaf it sets, {leaf.shape}, "
                                 f"got {value.shape}")
            leaves.append(np.asarray(value))
        for key, obj in (("policy", p), ("plant", f)):
            if not any(obj is c for c in choices[key]):
                choices[key].append(obj)
        resolved.append({"policy": next(j for j, c in enumerate(choices["policy"]) if c is p),
                         "plant": next(j for j, c in enumerate(choices["plant"]) if c is f),
                         "u0": np.asarray(u), "noise_std": float(noise), "values": leaves})

    check_writable_folder(out, "out")
    executor.check()
    labels = [{k: row[k][0] for k in swept if k in row} for row in rows]
    fingerprint = {
        "settings": digest((iterations, realizations, seed, width, keep, list(params))),
        "params": digest(list(params.values())),
        "policies": digest(choices["policy"]),
        "plants": digest(choices["plant"]),
        "configurations": digest([(r["policy"], r["plant"], r["u0"], r["noise_std"], r["values"], labels[i])
                                  for i, r in enumerate(resolved)]),
    }

    # groups of one (policy, plant) pair, members in the order (configuration, realization)
    keys = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(seed), realizations)))
    order = list(dict.fromkeys((r["policy"], r["plant"]) for r in resolved))
    members = {g: [(c, r) for c, row in enumerate(resolved) if (row["policy"], row["plant"]) == g
                   for r in range(realizations)] for g in order}
    total = sum(len(m) for m in members.values())
    manifest = _read_manifest(out)
    chunk_size = _chunk_size(chunk_size, width, total, executor.workers, manifest)
    groups, tasks, chunks = [], [], []
    sweeps_u0 = "u0" in swept
    sweeps_noise = "noise_std" in swept
    for gi, (pi, fi) in enumerate(order):
        rows_g = [resolved[c] for c, _ in members[(pi, fi)][::realizations]]
        noisy = any(r["noise_std"] > 0 for r in rows_g)
        first = rows_g[0]
        groups.append(_Group(choices["policy"][pi], tuple(params.values()), choices["plant"][fi],
                             None if sweeps_u0 else jnp.asarray(first["u0"]),
                             None if sweeps_noise else jnp.asarray(first["noise_std"]),
                             noisy, iterations, width, keep))
        items = members[(pi, fi)]
        for start in range(0, len(items), chunk_size):
            part = items[start:start + chunk_size]
            cs, rs = np.array([c for c, _ in part]), np.array([r for _, r in part])
            values = tuple(np.stack([resolved[c]["values"][j] for c in cs]) for j in range(len(params)))
            tasks.append(_Task(gi, values, np.stack([resolved[c]["u0"] for c in cs]) if sweeps_u0 else None,
                               np.array([resolved[c]["noise_std"] for c in cs]) if sweeps_noise else None,
                               keys[rs]))
            chunks.append({"configs": cs.tolist(), "realizations": rs.tolist()})
    manifest_new = {"format": SWEEP_FORMAT, "version": SWEEP_VERSION, "fingerprint": fingerprint,
                    "chunk_size": chunk_size, "width": width, "iterations": iterations,
                    "realizations": realizations, "seed": seed, "keep": list(keep), "keys": swept,
                    "configs": labels, "chunks": len(chunks), "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    if manifest is None:
        _write_json(out / MANIFEST, manifest_new)
        (out / CHUNKS).mkdir(exist_ok=True)
    else:
        _check_same_sweep(out, manifest, manifest_new)
    return {"out": out, "executor": executor, "groups": groups, "tasks": tasks, "chunks": chunks,
            "manifest": manifest_new}


def _configurations(grid, configs, params) -> list[dict]:
    """Rows key → (label, value)."""
    if grid is not None and configs is not None:
        raise ValueError("give grid or configs, not both")
    known = (*params, "noise_std", *OBJECT_KEYS)
    if grid is None and configs is None:
        return [{}]
    if grid is not None:
        if not isinstance(grid, dict) or not grid:
            raise ValueError("grid must be a non-empty dict key -> values")
        axes = []
        for key, values in grid.items():
            _check_key(key, known, "grid")
            axes.append([(key, label, value) for label, value in _labelled(key, values, "grid")])
        return [{k: (label, v) for k, label, v in combo} for combo in itertools.product(*axes)]
    if not isinstance(configs, (list, tuple)) or not configs or not all(isinstance(c, dict) for c in configs):
        raise ValueError("configs must be a non-empty list of dicts key -> value")
    seen = {key: [] for key in OBJECT_KEYS}
    rows = []
    for i, config in enumerate(configs):
        row = {}
        for key, value in config.items():
            _check_key(key, known, f"configs[{i}]")
            if key in OBJECT_KEYS:
                objs = seen[key]
                j = next((j for j, o in enumerate(objs) if o is value), None)
                if j is None:
                    objs.append(value)
                    j = len(objs) - 1
                row[key] = (f"{key}{j}", value)
            else:
                row[key] = (_number_label(value), value)
        rows.append(row)
    return rows


def _check_key(key, known, where):
    if key not in known:
        raise ValueError(f"{where}: unknown configuration key {key!r}; known: {', '.join(map(repr, known))} "
                         "(policy parameters are named in params)")


def _labelled(key, values, where):
    if key in OBJECT_KEYS:
        if isinstance(values, dict):
            pairs = list(values.items())
        elif isinstance(values, (list, tuple)):
            pairs = [(f"{key}{i}", v) for i, v in enumerate(values)]
        else:
            raise ValueError(f"{where}[{key!r}] must be a dict name -> {key} or a list")
        if any(not isinstance(name, str) for name, _ in pairs):
            raise ValueError(f"{where}[{key!r}]: names must be strings")
    elif isinstance(values, dict):
        pairs = list(values.items())
    else:
        try:
            arr = np.asarray(values, np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}[{key!r}] must be numbers (a list or an array with a leading axis)") from err
        if arr.ndim == 0:
            raise ValueError(f"{where}[{key!r}] must be a list of values, got a scalar")
        pairs = [(_number_label(v), v) for v in arr]
    if not pairs:
        raise ValueError(f"{where}[{key!r}] is empty")
    return pairs


def _number_label(value):
    arr = np.asarray(value)
    return float(arr) if arr.ndim == 0 and np.issubdtype(arr.dtype, np.number) else f"#{digest(arr)[:8]}"


def _chunk_size(chunk_size, width, total, workers, manifest):
    if chunk_size is None:
        if manifest is not None:
            return manifest["chunk_size"]
        per_worker = -(-total // (4 * workers * width))  # calls of `width` per chunk for 4 chunks a worker
        return width * max(1, min(8, per_worker))
    check_int(chunk_size, "chunk_size")
    if chunk_size % width:
        raise ValueError(f"chunk_size must be a multiple of width = {width}, got {chunk_size}")
    return chunk_size


# -- the folder ---------------------------------------------------------------------------------

def _write_json(path: Path, data) -> None:
    with atomic_write(path, "w") as f:
        json.dump(data, f, indent=1)


def _read_manifest(out: Path):
    path = out / MANIFEST
    if not path.exists():
        if any(out.iterdir()):
            raise ValueError(f"out {out} is not empty and holds no sweep ({MANIFEST} missing): choose another folder")
        return None
    try:
        manifest = json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"out {out}: {MANIFEST} is unreadable: {err}") from err
    if manifest.get("format") != SWEEP_FORMAT or manifest.get("version") != SWEEP_VERSION:
        raise ValueError(f"out {out} holds a sweep of format {manifest.get('format')} version "
                         f"{manifest.get('version')}; this jaxilc writes {SWEEP_FORMAT} version {SWEEP_VERSION}")
    return manifest


def _check_same_sweep(out, was, now):
    differ = [part for part in now["fingerprint"] if was["fingerprint"].get(part) != now["fingerprint"][part]]
    if differ:
        raise ValueError(f"out {out} holds another sweep: its {', '.join(differ)} differ from this one's; "
                         "choose another folder (nothing was overwritten)")
    if was["chunk_size"] != now["chunk_size"]:
        raise ValueError(f"out {out} holds this sweep in chunks of {was['chunk_size']}: pass chunk_size="
                         f"{was['chunk_size']} or None to continue it")


def _chunk_path(out: Path, index: int) -> Path:
    return out / CHUNKS / f"chunk-{index:06d}.npz"


def _finished_chunks(out: Path, plan) -> set:
    done = set()
    for i, chunk in enumerate(plan["chunks"]):
        path = _chunk_path(out, i)
        if not path.exists():
            continue
        try:
            data = _read_chunk(path)
        except ValueError as err:
            warnings.warn(f"{err}: it is computed again", stacklevel=3)
            continue
        if data["configs"].tolist() == chunk["configs"] and data["realizations"].tolist() == chunk["realizations"]:
            done.add(i)
    return done


def _write_chunk(out: Path, index: int, plan, result) -> None:
    chunk = plan["chunks"][index]
    arrays = {f"field_{f}": a for f, a in result["fields"].items()}
    arrays["configs"] = np.asarray(chunk["configs"])
    arrays["realizations"] = np.asarray(chunk["realizations"])
    arrays["env"] = np.frombuffer(json.dumps(result["env"]).encode(), np.uint8)
    body = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in arrays.values())).hexdigest()
    arrays["checksum"] = np.frombuffer(body.encode(), np.uint8)
    atomic_savez(_chunk_path(out, index), arrays)


def _read_chunk(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        checksum = arrays.pop("checksum").tobytes().decode()
    except Exception as err:
        raise ValueError(f"{path} is truncated or corrupted") from err
    if hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in arrays.values())).hexdigest() != checksum:
        raise ValueError(f"{path} is corrupted (checksum)")
    arrays["env"] = json.loads(arrays["env"].tobytes())
    return arrays


def _assemble(out: Path) -> SweepResult:
    manifest = _read_manifest(out)
    n_configs, R = len(manifest["configs"]), manifest["realizations"]
    result, envs, missing = {}, [], []
    for i in range(manifest["chunks"]):
        path = _chunk_path(out, i)
        if not path.exists():
            missing.append(i)
            continue
        data = _read_chunk(path)
        envs.append(json.dumps(data["env"], sort_keys=True))
        for f in manifest["keep"]:
            a = data[f"field_{f}"]
            if f not in result:
                result[f] = np.zeros((n_configs, R, *a.shape[1:]), a.dtype)
            result[f][data["configs"], data["realizations"]] = a
    if missing:
        raise ValueError(f"{out}: {len(missing)} of {manifest['chunks']} chunks are not done yet "
                         f"(first: {missing[0]}); run the same sweep again to finish it")
    if len(set(envs)) > 1:
        warnings.warn(f"{out}: chunks were computed in {len(set(envs))} different environments (jaxlib, CPU or "
                      "core count): their bits may differ from a run on one machine", stacklevel=3)
    summary = summarize(result["rms"]) if "rms" in result else None
    if not (out / RESULTS).exists():
        atomic_savez(out / RESULTS, result)
        if summary is not None:
            _write_summary(out / SUMMARY, manifest, result, summary)
    return SweepResult(manifest["configs"], result, summary, out)


def _write_summary(path: Path, manifest, result, summary: RMSSummary) -> None:
    failed = None
    if "status" in result:
        from jaxilc._status import Status

        failed = Status.rejected(result["status"]).any(axis=2).sum(axis=1)
    with atomic_write(path, "w") as f:
        writer = csv.writer(f)
        head = ["config", *manifest["keys"], "realizations", "rms_initial_mean", "rms_final_mean", "rms_final_std",
                "rms_final_median", "rms_final_q05", "rms_final_q95"]
        writer.writerow([*head, *(["realizations_with_failed_steps"] if failed is not None else [])])
        for c, labels in enumerate(manifest["configs"]):
            row = [c, *(labels.get(k, "") for k in manifest["keys"]), manifest["realizations"],
                   repr(float(summary.mean[c, 0])),
                   *(repr(float(s[c, -1])) for s in (summary.mean, summary.std, summary.median, summary.q05,
                                                       summary.q95))]
            writer.writerow([*row, *([int(failed[c])] if failed is not None else [])])


def load_sweep(out) -> SweepResult:
    """The :class:`SweepResult` of the finished sweep in folder ``out``; ``ValueError`` if
    chunks are missing (a rerun of the same :func:`sweep` finishes it)."""
    out = Path(out)
    if not (out / MANIFEST).is_file():
        raise ValueError(f"{out} holds no sweep ({MANIFEST} missing)")
    return _assemble(out)

