"""``jaxilc loop``: one trial at a time on a machine, through files, with the state on disk.

The folder is the whole conversation between the learning loop and the machine:

- ``u_0000.npy`` … : the input of trial ``k``, written by jaxilc (``(N, m_u)``);
- ``y_0000.npy`` … : the measurement of trial ``k``, written by the machine's software
  (``(N, m)``; write it to a temporary name and rename it, so it never appears half-written);
- ``state.npz``: the policy state after the last processed trial (:func:`jaxilc.save_state`);
- ``trials.csv``: one row per processed trial (status, step norm, η, measured rms).

Each processed trial writes ``u_{k+1}`` first and the state second, both atomically. A crash
between the measurement and the state only means the trial is processed again on restart,
giving the same bits, so nothing is lost and nothing is applied twice.
"""

from __future__ import annotations

import csv
import io
import runpy
import time
from pathlib import Path

import numpy as np

from jaxilc._files import atomic_write, check_writable_folder
from jaxilc._persist import load_state, save_state
from jaxilc._policy import Policy
from jaxilc._status import Status

FORMATS = ("npy", "csv")
STATE = "state.npz"
LOG = "trials.csv"
_COLUMNS = ("trial", "status", "step_norm", "eta", "qp_iterations", "limit_excess", "measured_rms")


def load_setup(path) -> tuple[Policy, np.ndarray | None]:
    """``(policy, u0 or None)`` from a Python file that defines ``policy`` (a jaxilc Policy)
    and optionally ``u0``."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--setup {path}: no such file")
    namespace = runpy.run_path(str(path))
    policy = namespace.get("policy")
    if not isinstance(policy, Policy):
        raise ValueError(f"--setup {path} must define `policy`, a jaxilc Policy (e.g. jaxilc.SQPILC)")
    u0 = namespace.get("u0")
    return policy, None if u0 is None else np.asarray(u0, np.float64)


def trial_file(folder: Path, kind: str, trial: int, fmt: str) -> Path:
    """``folder/{kind}_{trial:04d}.{fmt}`` (kind ``"u"`` or ``"y"``)."""
    return folder / f"{kind}_{trial:04d}.{fmt}"


def read_array(path: Path, fmt: str) -> np.ndarray:
    """A trajectory from ``.npy`` or ``.csv`` (comma-separated, one row per sample)."""
    try:
        if fmt == "npy":
            a = np.load(path, allow_pickle=False)
        else:
            a = np.loadtxt(path, delimiter=",", ndmin=2)
    except (OSError, ValueError, EOFError) as err:
        raise ValueError(f"{path} is unreadable (still being written?): {err}") from err
    return np.asarray(a, np.float64)


def write_array(path: Path, a: np.ndarray, fmt: str) -> None:
    """Write ``a`` atomically as ``.npy`` or ``.csv`` (every float printed exactly)."""
    a = np.asarray(a, np.float64)
    if fmt == "npy":
        buffer = io.BytesIO()
        np.save(buffer, a)
        with atomic_write(path) as f:
            f.write(buffer.getvalue())
    else:
        with atomic_write(path, "w") as f:
            np.savetxt(f, a, delimiter=",", fmt="%.17g")


def first_input(policy: Policy, u0) -> np.ndarray:
    """The first input the machine runs: ``policy.first_input`` of the checked ``u0`` (for
    SQP-ILC, projected onto the limits)."""
    return np.asarray(policy.first_input(policy.check_input(u0, "u0")), np.float64)


def check_folder(folder: Path, policy: Policy, u0, fmt: str) -> None:
    """Refuse, before any work, a folder that cannot be written or whose first input is not
    ``u0``, and a ``u0`` of the wrong shape."""
    if fmt not in FORMATS:
        raise ValueError(f"--format must be one of {FORMATS}, got {fmt!r}")
    check_writable_folder(folder, "--dir")
    if u0 is not None:
        u0 = first_input(policy, u0)
    first = trial_file(folder, "u", 0, fmt)
    fresh = not (folder / STATE).exists()
    if fresh and first.exists() and u0 is not None and not np.array_equal(read_array(first, fmt), u0):
        raise ValueError(f"{first} holds another first input than u0: use another --dir, or remove it")
    if fresh and not first.exists() and u0 is None:
        raise ValueError(f"{folder} has no {STATE} and no {first.name}: give the first input (--u0, or u0 in the setup)")


def advance(folder: Path, policy: Policy, u0=None, fmt: str = "npy") -> tuple[int, bool]:
    """Process the next trial of ``folder`` if its measurement is there: ``(trial, stepped)``,
    where ``trial`` is the trial whose measurement is awaited next."""
    state_path = folder / STATE
    if state_path.exists():
        saved = load_state(state_path, policy)
        state, trial, history = saved.state, saved.metadata["trial"], saved.metadata["history"]
        u_path = trial_file(folder, "u", trial, fmt)
        if not u_path.exists():  # removed by hand: the state knows it
            write_array(u_path, np.asarray(policy.input(state)), fmt)
    else:
        state, trial, history = None, 0, []
        u_path = trial_file(folder, "u", 0, fmt)
        if not u_path.exists():
            write_array(u_path, first_input(policy, u0), fmt)
    y_path = trial_file(folder, "y", trial, fmt)
    if not y_path.exists():
        return trial, False
    y = read_array(y_path, fmt)
    if y.shape != policy.problem.target.shape:
        raise ValueError(f"{y_path} has shape {y.shape} but the target has {policy.problem.target.shape}")
    if state is None:
        state = policy.init(read_array(u_path, fmt), y)
    state, info = policy.step(state, y)
    write_array(trial_file(folder, "u", trial + 1, fmt), np.asarray(policy.input(state)), fmt)
    history.append({"trial": trial, "status": Status(int(info.status)).name, "step_norm": float(info.step_norm),
                    "eta": float(info.eta), "qp_iterations": int(info.qp_iterations),
                    "limit_excess": float(info.limit_excess),
                    "measured_rms": float(policy.problem.rms(y))})
    save_state(state_path, policy, state, {"trial": trial + 1, "history": history})
    with atomic_write(folder / LOG, "w") as f:
        writer = csv.DictWriter(f, fieldnames=_COLUMNS)
        writer.writeheader()
        writer.writerows(history)
    return trial + 1, True


def loop(folder, policy: Policy, u0=None, *, fmt: str = "npy", wait: bool = False, poll: float = 1.0,
         until: int | None = None, log=print) -> int:
    """Process every measurement in ``folder`` (and, with ``wait``, keep polling every ``poll``
    seconds for the next one until trial ``until``); the trial awaited next."""
    folder = Path(folder)
    check_folder(folder, policy, u0, fmt)
    while True:
        try:
            trial, stepped = advance(folder, policy, u0, fmt)
        except ValueError as err:
            if not (wait and "still being written" in str(err)):
                raise
            trial, stepped = None, False
        if stepped:
            log(f"trial {trial - 1} processed: apply {trial_file(folder, 'u', trial, fmt).name}")
        if until is not None and trial is not None and trial >= until:
            return trial
        if not stepped:
            if not wait:
                log(f"waiting for {trial_file(folder, 'y', trial, fmt).name}")
                return trial
            time.sleep(poll)
