"""jaxilc.tune and its objective: gradients against central finite differences for each
kind of tuned parameter, a toy problem with a known optimum, the reparametrised bounds, a
poisoned realization, and the checks at the boundary."""

import warnings

import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxilc


def _fd_check(objective, ev, leaf, index, h=1e-5, rtol=1e-5):
    """Central difference of the objective along theta[leaf][index] against ev.grad."""
    def at(delta):
        theta = [jnp.asarray(t) for t in objective.theta0]
        theta[leaf] = theta[leaf].at[index].add(delta)
        return objective.evaluate(theta, grad=False).value

    fd = (at(h) - at(-h)) / (2 * h)
    assert abs(fd) > 0
    np.testing.assert_allclose(np.asarray(ev.grad[leaf])[index], fd, rtol=rtol)


def test_gradient_of_schedule_and_log_weights_matches_finite_differences(nonlinear_system):
    problem, plant, model = nonlinear_system
    policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(0.6, 0.5))
    objective = jaxilc.TuningObjective(
        policy, plant, problem.target, iterations=3, realizations=3, noise_std=1e-5,
        tuned=lambda p: (p.step_size.eta0, p.step_size.c, p.problem.Qa, p.problem.Ra),
        bounds=("unit", "positive", "positive", "positive"))
    ev = objective.evaluate(objective.theta0)
    assert not ev.skipped.any()
    np.testing.assert_allclose(ev.value, ev.values.mean(), rtol=1e-14)
    for leaf, index in ((0, ()), (1, ()), (2, (0, 0)), (2, (1, 1)), (3, ())):
        _fd_check(objective, ev, leaf, index)
    # the zero off-diagonal of Qa stays zero: no gradient reaches it
    assert float(ev.grad[2][0, 1]) == 0.0 and float(ev.grad[2][1, 0]) == 0.0


def test_gradient_of_a_per_iteration_schedule_area_and_quantile(nonlinear_system):
    problem, plant, model = nonlinear_system
    policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.per_iteration([0.9, 0.6, 0.5]))
    objective = jaxilc.TuningObjective(
        policy, plant, problem.target, iterations=3, realizations=4, noise_std=1e-5,
        tuned=lambda p: p.step_size.etas, bounds="unit", measure="area", quantile=0.7)
    ev = objective.evaluate(objective.theta0)
    np.testing.assert_allclose(ev.value, np.quantile(ev.values, 0.7), rtol=1e-14)
    for i in range(3):
        _fd_check(objective, ev, 0, (i,))

    # the bounds hold whatever the optimiser does: a step size stays in (0, 1], and the
    # descent direction here (longer steps) takes the first ones to a full step
    res = jaxilc.tune(policy, plant, problem.target, iterations=3, realizations=4, noise_std=1e-5,
                      tuned=lambda p: p.step_size.etas, bounds="unit", measure="area", quantile=0.7,
                      steps=4, optimizer=optax.adam(1.0), held_out=4, progress=False)
    assert res.params.shape == (5, 3)
    assert np.all((res.params > 0) & (res.params <= 1))
    assert np.any(res.params[-1] == 1.0)
    np.testing.assert_allclose(res.params[0], [0.9, 0.6, 0.5], rtol=1e-12)
    np.testing.assert_allclose(res.policy.step_size.etas, res.params[-1], rtol=1e-12)


def test_gradient_of_a_learning_gain_with_the_limit_penalty(linear_system):
    problem, plant, _, _ = linear_system
    policy = jaxilc.GradientILC(problem, plant, gain=2e-7)
    u0 = jnp.zeros_like(problem.target)
    objective = jaxilc.TuningObjective(policy, plant, u0, iterations=4, realizations=2, noise_std=1e-5,
                                       tuned=lambda p: p.gain, penalty=1e-3)
    ev = objective.evaluate(objective.theta0)
    # the law ignores the limits, and here its inputs break them: the penalty is in the value
    runs = jaxilc.study(policy, plant, u0, iterations=4, realizations=2, noise_std=1e-5)
    excess = [sum(float(jaxilc._tune.violation(problem, u)) for u in runs.result.u[0, r]) for r in range(2)]
    assert min(excess) > 0
    np.testing.assert_allclose(ev.values, runs.result.rms[0, :, -1] + 1e-3 * np.asarray(excess), rtol=1e-10)
    _fd_check(objective, ev, 0, ())


def _toy():
    """y = g ⊙ u, K = 1, noise-free: rms_1(β)² = mean((1 - β q g²)² ξ²), least at
    β* = Σ q g² ξ² / Σ q² g⁴ ξ²."""
    n = 16
    rng = np.random.default_rng(1)
    g = jnp.asarray(rng.uniform(0.5, 2.0, (n, 1)))
    target = jnp.asarray(rng.standard_normal((n, 1)))
    q = 3.0
    problem = jaxilc.TrackingProblem(target, 0.01, Qa=q, Ra=0.0)
    best = float(jnp.sum(q * g**2 * target**2) / jnp.sum(q**2 * g**4 * target**2))
    return problem, (lambda u: g * u), best


def test_tuning_a_toy_problem_reaches_its_known_optimum():
    problem, plant, best = _toy()
    policy = jaxilc.GradientILC(problem, plant, gain=0.05)
    res = jaxilc.tune(policy, plant, jnp.zeros_like(problem.target), iterations=1, tuned=lambda p: p.gain,
                      steps=100, optimizer=optax.sgd(1.0), realizations=1, held_out=1, noise_std=0.0,
                      progress=False)
    np.testing.assert_allclose(res.params[-1], best, rtol=1e-9)
    assert res.train[-1] < res.train[0]
    np.testing.assert_allclose(res.held_out, res.train, rtol=1e-14)  # no noise: the same runs
    assert not res.skipped.any() and res.seconds.shape == (100,)


def test_a_poisoned_realization_is_left_out_and_reported(linear_system):
    problem, plant, _, _ = linear_system
    policy = jaxilc.GradientILC(problem, plant, gain=2e-7)
    u0 = jnp.zeros_like(problem.target)
    clean = jaxilc.study(policy, plant, u0, iterations=3, realizations=4, noise_std=3e-4, seed=5)
    peak = np.abs(clean.result.u[0]).max(axis=(1, 2, 3))  # per realization
    first, second = np.sort(peak)[::-1][:2]
    threshold = 0.5 * (first + second)

    def poisoned(u):  # a machine that fails (NaN) once the input grows past the threshold
        return plant(u) + jnp.where(jnp.max(jnp.abs(u)) > threshold, jnp.nan, 0.0)

    kwargs = {"iterations": 3, "realizations": 4, "noise_std": 3e-4, "seed": 5, "tuned": lambda p: p.gain}
    objective = jaxilc.TuningObjective(policy, poisoned, u0, **kwargs)
    ev = objective.evaluate(objective.theta0)
    bad = peak > threshold
    assert bad.sum() == 1
    np.testing.assert_array_equal(ev.skipped, bad)
    np.testing.assert_allclose(ev.value, clean.result.rms[0, ~bad, -1].mean(), rtol=1e-12)
    assert np.isfinite(float(ev.grad[0]))

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = jaxilc.tune(policy, poisoned, u0, **kwargs, steps=2, held_out=4, progress=False,
                          optimizer=optax.sgd(1e-3))
    assert res.skipped[0].sum() == 1 and np.all(np.isfinite(res.params))
    assert any("left out" in str(w.message) for w in caught)


@pytest.mark.parametrize("kwargs,match", [
    ({"tuned": "gain"}, "tuned must be a function"),
    ({"tuned": lambda p: p.model}, "numeric leaves"),
    ({"tuned": lambda p: p.nothing}, "where.policy. failed"),
    ({"bounds": "open"}, "bounds must be one of"),
    ({"bounds": ("unit", "unit")}, "one per tuned leaf"),
    ({"bounds": "unit", "gain": 1.5}, r"start in \(0, 1\]"),
    ({"measure": "best"}, "measure must be"),
    ({"quantile": 1.5}, "quantile must lie"),
    ({"penalty": -1.0}, "penalty must be non-negative"),
    ({"realizations": 0}, "realizations must be"),
    ({"held_out_seed": 0}, "held_out_seed must differ"),
    ({"optimizer": "adam"}, "optimizer must be an optax"),
    ({"steps": -1}, "steps must be"),
])
def test_bad_arguments_are_refused_by_name(linear_system, kwargs, match):
    problem, plant, _, _ = linear_system
    kwargs = dict(kwargs)
    policy = jaxilc.GradientILC(problem, plant, gain=kwargs.pop("gain", 2e-7))
    args = {"iterations": 2, "tuned": lambda p: p.gain, "steps": 1, "progress": False}
    with pytest.raises(ValueError, match=match):
        jaxilc.tune(policy, plant, jnp.zeros_like(problem.target), **{**args, **kwargs})
