r"""Tune a policy's numbers by gradient through the whole learning loop.

The objective of a policy :math:`\pi_x` with tuned parameters :math:`x` is a statistic over
noise realizations :math:`r = 1 … R` of one number per run,

.. math::

    m_r(x) = \underbrace{\mathrm{rms}_r(K)}_{\texttt{"final"}}
        \;\text{or}\; \underbrace{\tfrac1K \textstyle\sum_{k=1}^K \mathrm{rms}_r(k)}_{\texttt{"area"}}
        \;+\; \rho\, V_r,\qquad
    V_r = \sum_{k=0}^{K} \sum_{n} \sum_{i,a}
        \max\!\Big(\frac{|\partial^n u_k(i,a)|}{\ell_{n,a}} - 1,\, 0\Big)^2

(:math:`\partial^n` the input's v/a/j differences, :math:`\ell` the problem's limits,
:math:`\rho` the ``penalty``): the mean of the :math:`m_r`, or their ``quantile``. The run
is :func:`jaxilc.run` with its noise, vmapped over the realizations: each gradient is one
batched forward and one backward pass through every trial, QP and model call.

Parameters keep their constraints by reparametrisation, :math:`x = T(\theta)`, with
:math:`\theta` free: ``"positive"`` :math:`x = x_0 \odot e^{\theta}` (log-scale; entries
that start at zero stay zero, e.g. the off-diagonal of a weight matrix), ``"unit"``
:math:`x = e^{\theta} \in (0, 1]` with :math:`\theta \le 0` kept by projection after each
step (a step size, full steps included), ``"real"`` :math:`x = x_0 + \theta`.
:math:`\theta_0` maps to the policy's own values.

A realization whose value or gradient is not finite, or whose run had a QP or measurement
fail, is left out of that step's objective and gradient (its share goes to the others) and
counted in the result; a step with no realization left is not taken.
"""

from __future__ import annotations

import time
import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxilc._checks import as_array, check_int, check_nonnegative
from jaxilc._leaves import mark_leaves, pick_leaves
from jaxilc._policy import Plant, Policy
from jaxilc._run import check_run, run_loop
from jaxilc._status import Status
from jaxilc._study import NOISE_STD

MEASURES = ("final", "area")
BOUNDS = ("positive", "unit", "real")  #: (0, ∞) log-scale, (0, 1] by projection, free


class Evaluation(NamedTuple):
    """The objective at one point: ``value`` (over the realizations kept; NaN if none),
    ``grad`` (:math:`\\partial\\,` value / :math:`\\partial\\theta`, a tuple like ``theta``; ``None``
    when not asked), each realization's ``values`` ``(R,)`` and which were ``skipped`` ``(R,)``."""

    value: float
    grad: tuple | None
    values: np.ndarray
    skipped: np.ndarray


class TuningObjective:
    r"""The tuning objective of ``policy`` on ``plant`` as a function of the free
    parameters :math:`\theta` (see the module docstring for the formula).

    Args:
        policy, plant, u0, iterations: as for :func:`jaxilc.run`.
        tuned: ``where(policy)`` picks the numeric leaf (or tuple of leaves) to tune, e.g.
            ``lambda p: (p.step_size.eta0, p.step_size.c)``.
        bounds: ``"positive"`` (default), ``"unit"`` or ``"real"``, one for all tuned leaves
            or a tuple with one per leaf.
        measure: ``"final"`` (rms after ``iterations``) or ``"area"`` (mean rms over
            iterations ``1 … K``: fast early descent).
        quantile: ``None`` (the mean over realizations) or ``q`` in ``[0, 1]``.
        penalty: :math:`\rho \ge 0`, the weight of the squared relative input-limit excess.
        realizations, noise_std, seed: the noise draws, as for :func:`jaxilc.study` (the same
            ``seed`` gives the same keys).

    ``theta0`` maps to the policy's values; ``project(theta)`` puts ``"unit"`` coordinates
    back on :math:`\theta \le 0`; ``params(theta)`` gives the tuned values,
    ``policy_at(theta)`` the policy holding them, ``evaluate(theta, grad=True)`` an
    :class:`Evaluation`. One compilation serves every ``theta`` (and every objective of the
    same structure and shapes).
    """

    def __init__(self, policy: Policy, plant: Plant, u0, *, iterations: int, tuned, bounds="positive",
                 measure: str = "final", quantile=None, penalty=0.0, realizations: int = 8,
                 noise_std=NOISE_STD, seed: int = 0):
        self.u0, self.noise_std, self.noisy = check_run(policy, plant, u0, iterations, noise_std)
        if not callable(tuned):
            raise ValueError("tuned must be a function where(policy) that picks the tuned leaves")
        leaves, self.several = pick_leaves(policy, tuned, "tuned")
        bounds = _check_bounds(bounds, len(leaves))
        if measure not in MEASURES:
            raise ValueError(f"measure must be one of {MEASURES}, got {measure!r}")
        if quantile is not None:
            quantile = float(as_array(quantile, "quantile", ndim=0))
            if not 0.0 <= quantile <= 1.0:
                raise ValueError(f"quantile must lie in [0, 1], got {quantile}")
        penalty = as_array(penalty, "penalty", ndim=0)
        check_nonnegative(penalty, "penalty")
        self.theta0 = tuple(_theta0(x, kind, i) for i, (x, kind) in enumerate(zip(leaves, bounds)))
        self.x0, self.bounds = tuple(leaves), bounds
        self.policy, self.plant, self.iterations, self.tuned = policy, plant, iterations, tuned
        self.measure, self.quantile, self.penalty = measure, quantile, penalty
        self.realizations = check_int(realizations, "realizations")
        self.seed = check_int(seed, "seed", minimum=0)
        self.keys = jax.random.split(jax.random.key(self.seed), self.realizations)
        # the leaves in the policy's own (flattening) order, and which tuned leaf each is
        mask = mark_leaves(policy, tuned, self.several, len(leaves))
        order = mark_leaves(policy, tuned, self.several, len(leaves), value=lambda i: i, other=-1)
        self._order = tuple(int(i) for i in jax.tree.leaves(eqx.filter(order, mask)))
        self._treedef = jax.tree.structure(eqx.filter(policy, mask))
        self._rest = eqx.filter(policy, mask, inverse=True)

    def with_noise(self, *, realizations: int, seed: int) -> TuningObjective:
        """The same objective over other noise realizations (e.g. held-out ones)."""
        return TuningObjective(self.policy, self.plant, self.u0, iterations=self.iterations, tuned=self.tuned,
                               bounds=self.bounds, measure=self.measure, quantile=self.quantile,
                               penalty=self.penalty, realizations=realizations, noise_std=self.noise_std,
                               seed=seed)

    def project(self, theta) -> tuple:
        """``theta`` with every ``"unit"`` coordinate at most 0 (its value at most 1)."""
        return tuple(jnp.minimum(t, 0.0) if kind == "unit" else t
                     for kind, t in zip(self.bounds, self._check_theta(theta)))

    def params(self, theta) -> tuple:
        """The tuned values :math:`x = T(\\theta)`, one array per tuned leaf."""
        return tuple(np.asarray(_transform(kind, t, x0))
                     for kind, t, x0 in zip(self.bounds, self._check_theta(theta), self.x0))

    def policy_at(self, theta) -> Policy:
        """The policy with the tuned leaves at :math:`T(\\theta)`."""
        x = tuple(jnp.asarray(v) for v in self.params(theta))
        return eqx.tree_at(self.tuned, self.policy, x if self.several else x[0])

    def evaluate(self, theta, grad: bool = True) -> Evaluation:
        """The objective (and its gradient) at ``theta``, skipping poisoned realizations."""
        theta = self._check_theta(theta)
        flat = [theta[i] for i in self._order]
        kinds = tuple(self.bounds[i] for i in self._order)
        x0 = [self.x0[i] for i in self._order]
        values, failed, g = _per_realization(
            flat, x0, kinds, self._treedef, self._rest, self.plant, self.u0, self.iterations, self.keys,
            self.noise_std, self.noisy, self.measure, self.penalty, grad)
        values, failed = np.asarray(values), np.asarray(failed)
        skipped = failed | ~np.isfinite(values)
        if grad:
            flat_g = [np.asarray(a) for a in g]
            for a in flat_g:
                skipped |= ~np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1)
        kept = ~skipped
        if not kept.any():
            return Evaluation(float("nan"), None, values, skipped)
        value, weights = self._aggregate(values[kept])
        if not grad:
            return Evaluation(value, None, values, skipped)
        summed = [np.tensordot(weights, a[kept], axes=1) for a in flat_g]
        out = [None] * len(summed)
        for j, i in enumerate(self._order):
            out[i] = jnp.asarray(summed[j])
        return Evaluation(value, tuple(out), values, skipped)

    def _aggregate(self, values: np.ndarray) -> tuple[float, np.ndarray]:
        """The statistic over the kept realizations and its weights ∂stat/∂m_r."""
        if self.quantile is None:
            return float(values.mean()), np.full(values.size, 1.0 / values.size)
        value, weights = jax.value_and_grad(lambda m: jnp.quantile(m, self.quantile))(jnp.asarray(values))
        return float(value), np.asarray(weights)

    def _check_theta(self, theta) -> tuple:
        theta = tuple(theta) if isinstance(theta, (tuple, list)) else (theta,)
        if len(theta) != len(self.theta0):
            raise ValueError(f"theta must hold {len(self.theta0)} arrays (one per tuned leaf), got {len(theta)}")
        out = []
        for i, (t, t0) in enumerate(zip(theta, self.theta0)):
            t = jnp.asarray(t, jnp.float64)
            if t.shape != t0.shape:
                raise ValueError(f"theta[{i}] has shape {t.shape} but the tuned leaf has {t0.shape}")
            out.append(t)
        return tuple(out)


def _check_bounds(bounds, n: int) -> tuple[str, ...]:
    bounds = (bounds,) * n if isinstance(bounds, str) else tuple(bounds)
    if len(bounds) != n:
        raise ValueError(f"bounds must be one of {BOUNDS} or a tuple of {n} of them (one per tuned leaf), "
                         f"got {len(bounds)}")
    for b in bounds:
        if b not in BOUNDS:
            raise ValueError(f"bounds must be one of {BOUNDS}, got {b!r}")
    return bounds


def _theta0(x, kind: str, i: int) -> jax.Array:
    x = np.asarray(x, np.float64)
    if kind == "positive":
        if np.any(x < 0) or not np.any(x > 0):
            raise ValueError(f"tuned leaf {i} with bounds 'positive' needs entries >= 0, not all zero "
                             f"(zeros stay zero), got {x}")
        return jnp.zeros(x.shape)
    if kind == "unit":
        if np.any(x <= 0) or np.any(x > 1):
            raise ValueError(f"tuned leaf {i} with bounds 'unit' must start in (0, 1], got {x}")
        return jnp.asarray(np.log(x))
    return jnp.zeros(x.shape)


def _transform(kind: str, theta, x0):
    if kind == "positive":
        return x0 * jnp.exp(theta)
    if kind == "unit":
        return jnp.exp(theta)
    return x0 + theta


def violation(problem, u) -> jax.Array:
    r""":math:`\sum_n \sum_{i,a} \max(|\partial^n u(i,a)| / \ell_{n,a} - 1, 0)^2` over the
    problem's input limits (0 when every limit holds)."""
    total = jnp.zeros((), u.dtype)
    for order, lim in problem.limits():
        excess = jnp.abs(problem.difference(u, order)) / lim - 1.0
        total = total + jnp.sum(jnp.maximum(excess, 0.0) ** 2)
    return total


@eqx.filter_jit
def _per_realization(flat, x0, kinds, treedef, rest, plant, u0, iterations, keys, noise_std, noisy,
                     measure, penalty, grad):
    def one(flat, key):
        tuned = jax.tree.unflatten(treedef, [_transform(k, t, x) for k, t, x in zip(kinds, flat, x0)])
        policy = eqx.combine(tuned, rest)
        res = run_loop(policy, plant, u0, iterations, key, noise_std, noisy)
        m = res.rms[-1] if measure == "final" else jnp.mean(res.rms[1:])
        m = m + penalty * jnp.sum(jax.vmap(lambda u: violation(policy.problem, u))(res.u))
        failed = jnp.any(Status.rejected(res.status))
        return m, failed

    if grad:
        (m, failed), g = jax.vmap(jax.value_and_grad(one, has_aux=True), in_axes=(None, 0))(flat, keys)
        return m, failed, g
    m, failed = jax.vmap(one, in_axes=(None, 0))(flat, keys)
    return m, failed, None


class TuneResult(NamedTuple):
    """What :func:`tune` found. ``policy``: the policy with the final tuned values;
    ``params``: their history, one ``(S+1, *shape)`` array per tuned leaf (a tuple when
    several were tuned), step 0 the start; ``train`` / ``held_out``: the objective ``(S+1,)``
    on the training realizations and on the held-out ones (never used for a gradient);
    ``skipped``: ``(S+1, R)`` training realizations left out of each step (non-finite value
    or gradient, or a failed QP); ``seconds``: wall time of each step ``(S,)``."""

    policy: Policy
    params: object
    train: np.ndarray
    held_out: np.ndarray
    skipped: np.ndarray
    seconds: np.ndarray


def tune(policy: Policy, plant: Plant, u0, *, iterations: int, tuned, bounds="positive", measure="final",
         quantile=None, penalty=0.0, steps: int = 30, optimizer=None, realizations: int = 8,
         held_out: int = 8, noise_std=NOISE_STD, seed: int = 0, held_out_seed: int | None = None,
         progress: bool = True) -> TuneResult:
    r"""Minimise a :class:`TuningObjective` over the ``tuned`` leaves of ``policy`` by
    ``steps`` steps of an optax ``optimizer`` (default ``optax.adam(0.05)``) on
    :math:`\theta`, the parameters' free coordinates.

    The gradient of each step comes from ``realizations`` noise draws of ``seed``; the
    objective is also reported, at every step, on ``held_out`` draws of ``held_out_seed``
    (default ``seed + 1``), which never enter a gradient. The arguments shared with
    :class:`TuningObjective` mean the same there.

    Example, the step-size schedule of SQP-ILC for the rms after 10 iterations::

        res = tune(policy, plant, u0, iterations=10,
                   tuned=lambda p: (p.step_size.eta0, p.step_size.c), bounds=("unit", "positive"))
        res.policy.step_size, res.held_out[-1]
    """
    import tqdm

    objective = TuningObjective(policy, plant, u0, iterations=iterations, tuned=tuned, bounds=bounds,
                                measure=measure, quantile=quantile, penalty=penalty,
                                realizations=realizations, noise_std=noise_std, seed=seed)
    steps = check_int(steps, "steps", minimum=0)
    held_out_seed = objective.seed + 1 if held_out_seed is None else check_int(held_out_seed, "held_out_seed", 0)
    if held_out_seed == objective.seed:
        raise ValueError("held_out_seed must differ from seed: held-out noise is never trained on")
    check = objective.with_noise(realizations=check_int(held_out, "held_out"), seed=held_out_seed)
    optimizer = optax.adam(0.05) if optimizer is None else optimizer
    if not isinstance(optimizer, optax.GradientTransformation):
        raise ValueError(f"optimizer must be an optax GradientTransformation, got {type(optimizer).__name__}")

    theta = objective.theta0
    state = optimizer.init(theta)
    history, train, checked, skipped, seconds = [], [], [], [], []
    bar = tqdm.tqdm(range(steps + 1), desc="tune", unit="step", disable=not progress)
    for step in bar:
        t0 = time.perf_counter()
        ev = objective.evaluate(theta, grad=step < steps)
        history.append(objective.params(theta))
        train.append(ev.value)
        skipped.append(ev.skipped)
        checked.append(check.evaluate(theta, grad=False).value)
        if step < steps:
            if ev.grad is not None:
                updates, state = optimizer.update(ev.grad, state, theta)
                theta = objective.project(optax.apply_updates(theta, updates))
            seconds.append(time.perf_counter() - t0)
        bar.set_postfix(train=f"{ev.value:.4g}", held_out=f"{checked[-1]:.4g}")
    skipped = np.asarray(skipped)
    if skipped.any():
        warnings.warn(f"tune: {int(skipped.sum())} of {skipped.size} realization-steps were left out "
                      "(non-finite value or gradient, or a failed QP); see TuneResult.skipped", stacklevel=2)
    params = tuple(np.stack([h[i] for h in history]) for i in range(len(objective.theta0)))
    return TuneResult(objective.policy_at(theta), params if objective.several else params[0],
                      np.asarray(train), np.asarray(checked), skipped, np.asarray(seconds))
