"""The policy state on disk, checked on the way back: a hardware loop that survives a crash.

:func:`save_state` writes the state of a policy after a trial, atomically and synced to the
disk, with what is needed to recognise it: the problem's fields, a digest of the policy
(its numbers, its structure, its model's code and weights), the state's structure and a
checksum of every array. :func:`load_state` refuses a file of another problem or policy, a
truncated or corrupted file or one of another format version, naming what differs, and
gives back the same bits that were saved.
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
import types
import zipfile
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from jaxilc._files import atomic_savez
from jaxilc._policy import Policy
from jaxilc._version import __version__

FORMAT = "jaxilc-state"
FORMAT_VERSION = 2  # 2: SQP-ILC's state holds its QP backend's state in ILCState.solver
_META = "__meta__"
_PROBLEM_FIELDS = ("target", "dt", "Qa", "Ra", "v_max", "a_max", "j_max", "workspace")
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


class SavedState(NamedTuple):
    """What :func:`load_state` gives back: the policy ``state`` and the ``metadata`` dict
    saved with it."""

    state: object
    metadata: dict


def digest(obj) -> str:
    """A SHA-256 of what ``obj`` computes with: every array's dtype, shape and bytes, every
    number and string, a pytree's structure (object addresses left out), and for a function
    its code, constants and the values it closes over, followed recursively. Equal for the
    same plant or policy rebuilt in another process; different when a weight, a limit or
    the model's code changes."""
    h = hashlib.sha256()
    _feed(h, obj, set())
    return h.hexdigest()


def _feed(h, obj, seen: set) -> None:
    if isinstance(obj, (bool, int, float, complex, str, bytes, type(None))):
        h.update(f"{type(obj).__name__}:{obj!r};".encode())
    elif isinstance(obj, (np.ndarray, np.generic, jax.Array)):
        if isinstance(obj, jax.Array) and jax.dtypes.issubdtype(obj.dtype, jax.dtypes.prng_key):
            obj = jax.random.key_data(obj)
        a = np.ascontiguousarray(obj)
        h.update(f"array:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    elif isinstance(obj, (types.ModuleType, type)):
        h.update(f"{type(obj).__name__}:{getattr(obj, '__module__', '')}.{obj.__qualname__ if isinstance(obj, type) else obj.__name__};".encode())
    elif id(obj) in seen:
        h.update(b"cycle;")
    elif isinstance(obj, functools.partial):
        seen.add(id(obj))
        h.update(b"partial;")
        _feed(h, (obj.func, obj.args, obj.keywords), seen)
    elif isinstance(obj, (types.FunctionType, types.MethodType)):
        seen.add(id(obj))
        if isinstance(obj, types.MethodType):
            _feed(h, obj.__self__, seen)
            obj = obj.__func__
        code = obj.__code__
        h.update(f"function:{obj.__module__}.{obj.__qualname__};".encode())
        _feed_code(h, code)
        for cell in obj.__closure__ or ():
            try:
                _feed(h, cell.cell_contents, seen)
            except ValueError:  # an empty cell
                h.update(b"empty;")
        _feed(h, obj.__defaults__, seen)
        _feed(h, getattr(obj, "__wrapped__", None), seen)
    elif isinstance(obj, (list, tuple)) and type(obj) in (list, tuple):
        seen.add(id(obj))
        h.update(f"{type(obj).__name__}:{len(obj)};".encode())
        for item in obj:
            _feed(h, item, seen)
    elif isinstance(obj, dict):
        seen.add(id(obj))
        h.update(f"dict:{len(obj)};".encode())
        for key in sorted(obj, key=repr):
            _feed(h, key, seen)
            _feed(h, obj[key], seen)
    else:
        seen.add(id(obj))
        leaves, treedef = jax.tree_util.tree_flatten(obj)
        if len(leaves) == 1 and leaves[0] is obj:  # not a pytree node: an opaque object
            if callable(obj) and hasattr(obj, "__wrapped__"):  # jax.jit, functools.wraps
                h.update(b"wrapped;")
                _feed(h, obj.__wrapped__, seen)
                return
            h.update(f"object:{type(obj).__module__}.{type(obj).__qualname__};".encode())
            state = getattr(obj, "__dict__", None)
            if state is not None:
                _feed(h, state, seen)
            else:
                h.update(_ADDRESS.sub("", repr(obj)).encode())
            return
        h.update(f"pytree:{_ADDRESS.sub('', str(treedef))};".encode())
        for leaf in leaves:
            _feed(h, leaf, seen)


def _feed_code(h, code) -> None:
    h.update(code.co_code)
    h.update(repr(code.co_names).encode())
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            _feed_code(h, const)
        else:
            h.update(repr(const).encode())


def problem_summary(problem) -> dict:
    """``{"N": …, "m": …, field: digest}`` for the fields of a :class:`TrackingProblem`."""
    summary = {"N": problem.n_samples, "m": problem.n_outputs}
    summary.update({name: digest(getattr(problem, name)) for name in _PROBLEM_FIELDS})
    return summary


def _policy_without_problem(policy):
    return [(jax.tree_util.keystr(path), leaf)
            for path, leaf in jax.tree_util.tree_flatten_with_path(policy, is_leaf=lambda x: x is policy.problem)[0]
            if leaf is not policy.problem], _ADDRESS.sub("", str(jax.tree.structure(policy)))


def policy_summary(policy: Policy) -> dict:
    """The problem's :func:`problem_summary`, the policy's class and a digest of the rest."""
    return {"class": type(policy).__qualname__, "problem": problem_summary(policy.problem),
            "digest": digest(_policy_without_problem(policy))}


def save_state(path, policy: Policy, state, metadata: dict | None = None) -> None:
    """Write ``state`` of ``policy`` to ``path`` (``.npz``) atomically: a crash or a power
    cut during the write leaves the previous file; the new one is synced to the disk before
    it replaces it. ``metadata`` (JSON-serialisable, e.g. the trial number) is saved with it
    and given back by :func:`load_state`."""
    if not isinstance(policy, Policy):
        raise ValueError(f"policy must be a jaxilc Policy, got {type(policy).__name__}")
    try:
        user = json.loads(json.dumps({} if metadata is None else metadata))
    except (TypeError, ValueError) as err:
        raise ValueError(f"metadata must be JSON-serialisable: {err}") from err
    if not isinstance(user, dict):
        raise ValueError(f"metadata must be a dict, got {type(metadata).__name__}")
    flat, treedef = jax.tree_util.tree_flatten_with_path(state)
    arrays, leaves = {}, []
    for i, (path_, leaf) in enumerate(flat):
        if not isinstance(leaf, (jax.Array, np.ndarray, np.generic)):
            raise ValueError(f"state leaf {jax.tree_util.keystr(path_)} is a {type(leaf).__name__}, not an array")
        key_impl = None
        if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            key_impl = str(jax.random.key_impl(leaf))
            leaf = jax.random.key_data(leaf)
        a = np.asarray(leaf)
        arrays[f"leaf_{i}"] = a
        leaves.append({"path": jax.tree_util.keystr(path_), "dtype": a.dtype.str, "shape": list(a.shape),
                       "sha256": hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest(),
                       "key_impl": key_impl})
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "jaxilc": __version__,
            "policy": policy_summary(policy), "input_shape": list(np.shape(policy.input(state))),
            "structure": _ADDRESS.sub("", str(treedef)), "leaves": leaves, "metadata": user}
    arrays[_META] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    atomic_savez(path, arrays)


def load_state(path, policy: Policy) -> SavedState:
    """The state saved by :func:`save_state` at ``path``, for ``policy``; ``ValueError`` if the
    file is truncated or corrupted, of another format version, or from another problem (N,
    target, weights, limits, workspace), policy (class, parameters, model) or state
    structure, naming what differs."""
    path = Path(path)
    if not isinstance(policy, Policy):
        raise ValueError(f"policy must be a jaxilc Policy, got {type(policy).__name__}")
    if not path.is_file():
        raise ValueError(f"{path}: no such state file")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        raise ValueError(f"{path} is truncated or corrupted (not a readable .npz: {err})") from err
    try:
        meta = json.loads(arrays.pop(_META).tobytes())
    except (KeyError, ValueError) as err:
        raise ValueError(f"{path} is not a jaxilc state file (no readable metadata)") from err
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a jaxilc state file")
    if meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path} has state format version {meta.get('version')} (written by jaxilc "
                         f"{meta.get('jaxilc')}); this jaxilc reads version {FORMAT_VERSION}")
    _check_policy(path, meta["policy"], policy_summary(policy))
    leaves = []
    for i, info in enumerate(meta["leaves"]):
        a = arrays.get(f"leaf_{i}")
        if a is None or a.dtype.str != info["dtype"] or list(a.shape) != info["shape"] or \
                hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest() != info["sha256"]:
            raise ValueError(f"{path} is corrupted: the array of {info['path']} does not match its checksum")
        leaf = jax.numpy.asarray(a)
        if info["key_impl"] is not None:
            leaf = jax.random.wrap_key_data(leaf, impl=info["key_impl"])
        leaves.append(leaf)
    shape = tuple(meta["input_shape"])
    like = jax.eval_shape(policy.init, jax.ShapeDtypeStruct(shape, np.float64),
                          jax.ShapeDtypeStruct(policy.problem.target.shape, np.float64))
    like_flat, treedef = jax.tree_util.tree_flatten_with_path(like)
    if _ADDRESS.sub("", str(treedef)) != meta["structure"] or len(like_flat) != len(leaves):
        raise ValueError(f"{path} holds a state of another structure than this policy's "
                         f"({type(policy).__qualname__}.init gives {len(like_flat)} arrays, the file {len(leaves)})")
    for (path_, want), got in zip(like_flat, leaves):
        if want.shape != got.shape or want.dtype != got.dtype:
            raise ValueError(f"{path}: state leaf {jax.tree_util.keystr(path_)} has shape {got.shape} "
                             f"{got.dtype}, this policy's has {want.shape} {want.dtype}")
    return SavedState(jax.tree.unflatten(treedef, leaves), meta["metadata"])


def _check_policy(path, saved: dict, current: dict) -> None:
    if saved["class"] != current["class"]:
        raise ValueError(f"{path} holds the state of a {saved['class']}, not of this {current['class']}")
    was, now = saved["problem"], current["problem"]
    if (was["N"], was["m"]) != (now["N"], now["m"]):
        raise ValueError(f"{path} is from another problem: N = {was['N']}, {was['m']} outputs "
                         f"(this problem: N = {now['N']}, {now['m']} outputs)")
    differ = [name for name in _PROBLEM_FIELDS if was[name] != now[name]]
    if differ:
        raise ValueError(f"{path} is from another problem: its {', '.join(differ)} differ from this problem's")
    if saved["digest"] != current["digest"]:
        raise ValueError(f"{path} is from another {current['class']}: the same problem, but other parameters, "
                         "model or settings")
