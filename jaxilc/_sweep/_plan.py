"""A sweep's plan: every configuration resolved and checked before any work, members grouped
by (policy, plant) and cut into chunks."""

from __future__ import annotations

import itertools
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._checks import as_array, check_int
from jaxilc._files import check_writable_folder
from jaxilc._leaves import pick_leaves
from jaxilc._persist import digest
from jaxilc._policy import Policy
from jaxilc._run import ILCResult, check_run
from jaxilc._sweep._executors import InProcess
from jaxilc._sweep._folder import (
    CHUNKS,
    MANIFEST,
    SWEEP_FORMAT,
    SWEEP_VERSION,
    check_same_sweep,
    read_manifest,
    write_json,
)

OBJECT_KEYS = ("policy", "plant", "u0")
"""Configuration keys whose values are objects (named in a dict, or numbered in a list)."""
FIELDS = ILCResult._fields
KEEP = ("rms", "step_norm", "eta", "status", "qp_iterations")
"""The result fields a sweep keeps by default: the ``(K+1,)`` and ``(K,)`` ones (``u``, ``y``
and ``p`` are ``(K+1, N, ·)`` per member: ask for them with ``keep``)."""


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


class Plan(NamedTuple):
    """A checked sweep, ready to run: the folder and executor, the groups every chunk of a
    (policy, plant) pair shares, one task and one chunk record (its configurations and
    realizations) per chunk, and the manifest written to (or found in) the folder."""

    out: Path
    executor: object
    groups: list
    tasks: list
    chunks: list
    manifest: dict


def plan(policy, plant, u0, out, iterations, realizations, grid, configs, params, noise_std, seed, width,
         chunk_size, keep, executor) -> Plan:
    """Every check of a :func:`~jaxilc.sweep` before any work, and its chunks."""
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
    manifest = read_manifest(out)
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
        write_json(out / MANIFEST, manifest_new)
        (out / CHUNKS).mkdir(exist_ok=True)
    else:
        check_same_sweep(out, manifest, manifest_new)
    return Plan(out, executor, groups, tasks, chunks, manifest_new)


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

