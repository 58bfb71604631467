r"""The whole ILC loop as one ``lax.scan``: experiments, noise, done-mask.

Trial ``k = 0 … K``: :math:`y_k = f(u_k) + w_k`, :math:`w_k \sim \mathcal N(0, \sigma_w^2)` per
sample and axis; trials ``0 … K-1`` each feed one policy step, so ``K`` iterations cost
``K + 1`` experiments and return ``K + 1`` inputs. ``jax.jit``, ``jax.vmap`` and ``jax.grad``
compose with :func:`run`.
"""

from __future__ import annotations

import contextlib
import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._checks import as_array, check_int, check_nonnegative, is_concrete
from jaxilc._policy import Plant, Policy, StepInfo
from jaxilc._status import Status


class ILCResult(NamedTuple):
    """Trajectories of a run; leading axis is the trial.

    ``u``, ``y`` (measured), ``p``: ``(K+1, N, ·)`` with ``u[0] = u0``, ``p[0] = y[0]``;
    ``rms``: ``(K+1,)`` of the noise-free ``plant(u[k])``; ``step_norm`` ``||Δz*||``,
    ``eta``, ``status`` (:class:`Status`), ``qp_iterations`` and ``qp_path``
    (:class:`Path`): ``(K,)`` per iteration. Iterations after convergence
    (``status == CONVERGED``) report ``step_norm = eta = 0``. ``limit_excess`` ``(K+1,)``:
    each applied input's :meth:`~jaxilc.TrackingProblem.limit_excess` (0: every v/a/j
    limit met). ``u[0]`` is the first input applied, ``policy.first_input(u0)``.
    """

    u: jax.Array
    y: jax.Array
    p: jax.Array
    rms: jax.Array
    step_norm: jax.Array
    eta: jax.Array
    status: jax.Array
    qp_iterations: jax.Array
    qp_path: jax.Array
    limit_excess: jax.Array


def run(
    policy: Policy,
    plant: Plant,
    u0,
    iterations: int,
    *,
    key: jax.Array | None = None,
    noise_std=0.0,
    progress: bool = False,
) -> ILCResult:
    """Run ``iterations`` steps of ``policy`` against ``plant`` (compiled once per structure
    and shapes: a policy or problem with new numbers reuses the compilation).

    Args:
        policy: a :class:`Policy` (e.g. :class:`SQPILC`).
        plant: the "real" system, a pure JAX function ``u (N, m_u) -> y (N, m)``.
        u0: initial input ``(N, m_u)``.
        iterations: number of policy steps ``K`` (a Python int; shapes depend on it).
        key: PRNG key for the measurement noise; required when ``noise_std`` may be > 0.
        noise_std: standard deviation of the additive white measurement noise.
        progress: show a progress bar of the trials on stderr while the run computes (its
            first update comes after the compilation).
    """
    u0, noise_std, noisy = check_run(policy, plant, u0, iterations, noise_std)
    if key is None:
        if noisy:
            raise ValueError("key is required when noise_std is not zero")
        key = jax.random.key(0)
    with progress_bar(progress, iterations, "run"):
        result = jax.block_until_ready(_run_jit(policy, plant, u0, iterations, key, noise_std, noisy, progress))
    warn_rejected(result.status, "run")
    return result


class _Bar:
    """The progress bar that the running :func:`run` or :func:`study` ticks from inside its
    trace (one at a time: a new one replaces it)."""

    current = None


def _tick(_):
    if _Bar.current is not None:
        _Bar.current.update(1)


@contextlib.contextmanager
def progress_bar(enabled: bool, total: int, what: str):
    """While it is open, every policy step of a ``run_loop(..., progress=True)`` ticks a
    ``tqdm`` bar of ``total`` steps (nothing when not ``enabled``)."""
    if not enabled:
        yield
        return
    import tqdm

    with tqdm.tqdm(total=total, desc=what, unit="trial") as bar:
        _Bar.current = bar
        try:
            yield
        finally:
            _Bar.current = None


class RejectedStepsWarning(UserWarning):
    """Steps of a :func:`run` or :func:`study` were rejected (the input stayed where it was)."""


def warn_rejected(status, where: str) -> None:
    """One :class:`RejectedStepsWarning` naming how many steps of ``status`` were rejected,
    for which :class:`Status`; nothing inside a trace (the codes are not known there)."""
    if not is_concrete(status):
        return
    codes = np.asarray(status)
    rejected = Status.rejected(codes)
    if not rejected.any():
        return
    found, counts = np.unique(codes[rejected], return_counts=True)
    reasons = "; ".join(f"{n} x {Status(int(c)).name}: {Status(int(c)).message}" for c, n in zip(found, counts))
    warnings.warn(f"{where}: {int(rejected.sum())} of {codes.size} steps were rejected ({reasons})",
                  RejectedStepsWarning, stacklevel=3)


def check_run(policy, plant, u0, iterations, noise_std):
    """The checks of :func:`run`'s arguments; ``(u0, noise_std, noisy)``."""
    if not isinstance(policy, Policy):
        raise ValueError(f"policy must be a jaxilc Policy (e.g. SQPILC), got {type(policy).__name__}")
    if not callable(plant):
        raise ValueError("plant must be a function u (N, m_u) -> y (N, m)")
    check_int(iterations, "iterations")
    u0 = policy.check_input(u0)
    out = jax.eval_shape(plant, u0)
    if out.shape != policy.problem.target.shape:
        raise ValueError(
            f"plant output has shape {out.shape} but the target has {policy.problem.target.shape}"
        )
    noisy = not (is_concrete(noise_std) and np.all(np.asarray(noise_std) == 0.0))
    noise_std = as_array(noise_std, "noise_std", ndim=0)
    check_nonnegative(noise_std, "noise_std")
    return u0, noise_std, noisy


def run_loop(policy: Policy, plant: Plant, u0, iterations: int, key, noise_std, noisy: bool,
             progress: bool = False) -> ILCResult:
    """:func:`run` without its checks (traceable; ``noisy`` is static)."""
    keys = jax.random.split(key, iterations + 1)
    problem = policy.problem

    def experiment(u, k):
        f = plant(u)
        w = noise_std * jax.random.normal(k, f.shape, f.dtype) if noisy else jnp.zeros_like(f)
        return f + w, problem.rms(f)

    def iteration(carry, k):
        state, y, done = carry
        # no lax.cond on `done`: under vmap it would broadcast every operand (the model's
        # weights, a kept QP set-up) to each member; `active` lets the policy skip its work
        new, info = policy.update(state, y, active=~done)
        frozen = StepInfo(jnp.zeros_like(info.du), jnp.zeros_like(info.dp), 0.0 * info.step_norm,
                          0.0 * info.eta, jnp.int32(Status.CONVERGED), jnp.zeros((), jnp.int32),
                          jnp.zeros((), jnp.int32), problem.limit_excess(policy.input(state)))
        # what the update passed through (data fixed for the run) stays as it is: a `where`
        # would, under vmap, copy it for every member
        pick = lambda a, b: a if a is b else jnp.where(done, a, b)
        state = jax.tree.map(pick, state, new)
        info = jax.tree.map(pick, frozen, info)
        done = done | ((info.status == Status.SOLVED) & (info.step_norm < policy.tol))
        if progress:  # one tick a step and member (a debug callback is called per member under vmap)
            jax.debug.callback(_tick, info.step_norm)
        y_next, rms = experiment(policy.input(state), k)
        outputs = (policy.input(state), y_next, state.p, rms, info.step_norm, info.eta, info.status,
                   info.qp_iterations, info.qp_path)
        return (state, y_next, done), outputs

    u0 = policy.first_input(u0)
    y0, rms0 = experiment(u0, keys[0])
    state0 = policy.init(u0, y0)  # a failed y0 is a status of the first step
    _, (u, y, p, rms, norm, eta, status, iters, path) = jax.lax.scan(
        iteration, (state0, y0, jnp.zeros((), bool)), keys[1:]
    )
    cat = lambda first, rest: jnp.concatenate([first[None], rest])
    u = cat(u0, u)
    excess = jax.vmap(problem.limit_excess)(u)
    return ILCResult(u, cat(y0, y), cat(y0, p), cat(rms0, rms), norm, eta, status, iters, path, excess)


_run_jit = eqx.filter_jit(run_loop)
