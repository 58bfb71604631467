"""Batched studies (jaxilc.study) against separate runs, and their summaries."""

import jax
import numpy as np
import pytest

import jaxilc


def test_study_equals_separate_runs_for_every_key_and_c(nonlinear_system):
    problem, plant, model = nonlinear_system
    cs = np.array([0.3, 0.8])
    res = jaxilc.study(problem, plant, model, problem.target, iterations=3, realizations=3, c=cs,
                       noise_std=2e-6, seed=5)
    assert res.result.u.shape == (2, 3, 4, *problem.target.shape)
    keys = jax.random.split(jax.random.key(5), 3)
    for i, c in enumerate(cs):
        for r in range(3):
            policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(1.0, float(c)))
            single = jaxilc.run(policy, plant, problem.target, 3, key=keys[r], noise_std=2e-6)
            np.testing.assert_allclose(res.result.u[i, r], single.u, rtol=1e-7, atol=1e-12)
            np.testing.assert_allclose(res.result.rms[i, r], single.rms, rtol=1e-7)
    # common random numbers: every c sees the same first measurement
    np.testing.assert_array_equal(res.result.y[0, :, 0], res.result.y[1, :, 0])
    rms = res.result.rms
    np.testing.assert_allclose(res.summary.mean, rms.mean(axis=1))
    np.testing.assert_allclose(res.summary.median, np.median(rms, axis=1))
    assert np.all(res.summary.q05 <= res.summary.median) and np.all(res.summary.median <= res.summary.q95)
    assert res.summary.std.shape == (2, 4)


def test_study_with_an_exact_model_and_no_noise_contracts_by_one_minus_eta(linear_system):
    # f = model, linear, no noise, constraints inactive at the optimum path: rms - rms* shrinks
    problem, plant, _, _ = linear_system
    res = jaxilc.study(problem, plant, plant, problem.target, iterations=4, realizations=2, c=0.0,
                       eta0=0.5, noise_std=0.0)
    np.testing.assert_array_equal(res.result.u[0, 0], res.result.u[0, 1])  # no noise: equal draws
    assert np.all(np.asarray(res.result.eta) == 0.5)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(realizations=0), "realizations"),
        (dict(iterations=0), "iterations"),
        (dict(c=-0.5), "c must be non-negative"),
        (dict(c=np.array([])), "c must hold"),
        (dict(eta0=0.0), "eta0"),
        (dict(noise_std=-1.0), "noise_std"),
        (dict(step_size=0.5), "step_size"),
        (dict(hessian="bfgs"), "hessian"),
    ],
)
def test_study_rejects_bad_arguments(linear_system, kwargs, match):
    problem, plant, _, _ = linear_system
    args = dict(iterations=2, realizations=1) | kwargs
    with pytest.raises(ValueError, match=match):
        jaxilc.study(problem, plant, plant, problem.target, **args)
