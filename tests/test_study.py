"""Batched studies (jaxilc.study) against separate runs, their summaries, compilation reuse."""

import jax
import numpy as np
import pytest

import jaxilc


def c_of(policy):
    return policy.step_size.c


def test_study_equals_separate_runs_for_every_key_and_c(nonlinear_system):
    problem, plant, model = nonlinear_system
    cs = np.array([0.3, 0.8])
    policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(1.0, 0.5))
    res = jaxilc.study(policy, plant, problem.target, iterations=3, realizations=3, over=(c_of, cs),
                       noise_std=2e-6, seed=5)
    assert res.result.u.shape == (2, 3, 4, *problem.target.shape)
    np.testing.assert_array_equal(res.values, cs)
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


def test_a_study_in_chunks_equals_the_batched_study(nonlinear_system):
    """P·R = 6 members one at a time, and in chunks of 4 (the last one padded), give the
    doubly vmapped study's results; so does a study without a sweep."""
    problem, plant, model = nonlinear_system
    policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(1.0, 0.5))
    common = {"iterations": 3, "realizations": 3, "noise_std": 2e-6, "seed": 2}
    for over in ((c_of, np.array([0.3, 0.8])), None):
        batched = jaxilc.study(policy, plant, problem.target, over=over, **common)
        for width in (1, 4):
            chunked = jaxilc.study(policy, plant, problem.target, over=over, width=width, **common)
            assert chunked.result.u.shape == batched.result.u.shape
            for a, b in zip(jax.tree.leaves(chunked.result), jax.tree.leaves(batched.result)):
                np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-12)
            np.testing.assert_allclose(chunked.summary.median, batched.summary.median, rtol=1e-7)


def test_a_sweep_over_several_leaves_and_a_problem_weight_equals_separate_runs(linear_system):
    problem, plant, _, _ = linear_system
    policy = jaxilc.SQPILC(problem, plant, step_size=jaxilc.power_decay(1.0, 0.5))
    cs, etas, ras = np.array([0.2, 0.9]), np.array([0.6, 1.0]), np.array([1e-3, 1e-1])
    swept = jaxilc.study(policy, plant, problem.target, iterations=3, realizations=1, noise_std=0.0,
                         over=(lambda p: (p.step_size.c, p.step_size.eta0, p.problem.Ra), (cs, etas, ras)))
    assert [v.tolist() for v in swept.values] == [cs.tolist(), etas.tolist(), ras.tolist()]
    for i in range(2):
        prob = jaxilc.TrackingProblem(problem.target, problem.dt, Qa=1e6, Ra=ras[i], v_max=0.2, a_max=2.0,
                                      j_max=100.0, workspace=(-0.03, 0.03))
        single = jaxilc.run(jaxilc.SQPILC(prob, plant, step_size=jaxilc.power_decay(etas[i], cs[i])),
                            plant, problem.target, 3)
        np.testing.assert_allclose(swept.result.u[i, 0], single.u, rtol=1e-9, atol=1e-14)
    assert not np.allclose(swept.result.u[0, 0], swept.result.u[1, 0])


def test_a_new_problem_policy_or_grid_of_the_same_shapes_reuses_the_compiled_study(linear_system):
    problem, _, G, c = linear_system
    traces = []

    def plant(u):
        traces.append(1)  # runs once per trace, never in compiled code
        return (G @ u.ravel() + c).reshape(u.shape)

    def study(prob, eta0, cs):
        policy = jaxilc.SQPILC(prob, plant, step_size=jaxilc.power_decay(eta0, 0.5))
        return jaxilc.study(policy, plant, prob.target, iterations=2, realizations=2, over=(c_of, cs))

    first = study(problem, 1.0, np.array([0.3, 0.6]))
    n = len(traces)
    moved = jaxilc.TrackingProblem(problem.target + 1e-3, problem.dt, Qa=2e6, Ra=1e-3, v_max=0.3, a_max=2.0,
                                   j_max=100.0, workspace=(-0.03, 0.03))
    second = study(moved, 0.7, np.array([0.1, 0.9]))
    assert len(traces) == n
    assert not np.allclose(first.result.u, second.result.u)


def test_study_with_an_exact_model_and_no_noise_draws_equal_realizations(linear_system):
    problem, plant, _, _ = linear_system
    policy = jaxilc.SQPILC(problem, plant, step_size=jaxilc.constant(0.5))
    res = jaxilc.study(policy, plant, problem.target, iterations=4, realizations=2, noise_std=0.0)
    assert res.values is None and res.result.u.shape[:2] == (1, 2)
    np.testing.assert_array_equal(res.result.u[0, 0], res.result.u[0, 1])  # no noise: equal draws
    assert np.all(np.asarray(res.result.eta) == 0.5)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"realizations": 0}, "realizations"),
        ({"iterations": 0}, "iterations"),
        ({"noise_std": -1.0}, "noise_std"),
        ({"width": 0}, "width"),
        ({"width": 1.5}, "width"),
        ({"over": c_of}, "over must be a pair"),
        ({"over": (lambda p: p.model, np.ones(2))}, "numeric leaves"),
        ({"over": (c_of, np.ones((2, 2)))}, r"need shape \(P"),
        ({"over": (c_of, np.ones(0))}, "positive leading size"),
        ({"over": (lambda p: (p.step_size.c, p.step_size.eta0), (np.ones(2), np.ones(3)))}, "same positive"),
        ({"over": (lambda p: (p.step_size.c, p.step_size.eta0), (np.ones(2),))}, "picks 2 leaves"),
        ({"over": (lambda p: p.nothing, np.ones(2))}, "where\\(policy\\) failed"),
    ],
)
def test_study_rejects_bad_arguments(linear_system, kwargs, match):
    problem, plant, _, _ = linear_system
    policy = jaxilc.SQPILC(problem, plant)
    args = {"iterations": 2, "realizations": 1} | kwargs
    with pytest.raises(ValueError, match=match):
        jaxilc.study(policy, plant, problem.target, **args)


def test_study_needs_a_policy(linear_system):
    problem, plant, _, _ = linear_system
    with pytest.raises(ValueError, match="policy must be a jaxilc Policy"):
        jaxilc.study(problem, plant, problem.target, iterations=2)


def test_an_optax_schedule_is_a_step_size(linear_system):
    import optax

    problem, plant, _, _ = linear_system
    policy = jaxilc.SQPILC(problem, plant, step_size=optax.exponential_decay(0.9, 1, 0.5))
    res = jaxilc.run(policy, plant, problem.target, 3)
    np.testing.assert_allclose(res.eta, 0.9 * 0.5 ** np.arange(1, 4), rtol=1e-6)
    assert np.all(np.asarray(res.status) == jaxilc.Status.SOLVED)
