"""run(): the scan, vmap over keys / c / weights, the done-mask, failure isolation."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxilc
from jaxilc._policy import psd_clip

K = 4


def _run_noisy(problem, plant, model, key, c=0.5, noise=2e-6):
    policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(1.0, c))
    return jaxilc.run(policy, plant, problem.target, K, key=key, noise_std=noise)


def test_result_shapes_and_initial_values(nonlinear_system):
    problem, plant, model = nonlinear_system
    res = _run_noisy(problem, plant, model, jax.random.key(0))
    N = problem.n_samples
    K = res.status.shape[0]
    assert res.u.shape == (K + 1, N, 2) and res.y.shape == (K + 1, N, 2) and res.p.shape == (K + 1, N, 2)
    assert res.rms.shape == (K + 1,) and res.status.shape == (K,) and res.eta.shape == (K,)
    assert res.qp_path.shape == (K,) and res.limit_excess.shape == (K + 1,)
    policy = jaxilc.SQPILC(problem, model)
    assert float(problem.limit_excess(problem.target)) > 0.1  # the target breaks a limit: projected
    np.testing.assert_allclose(res.u[0], policy.first_input(problem.target), rtol=0, atol=1e-15)
    assert float(np.max(res.limit_excess)) < 1e-9
    np.testing.assert_array_equal(res.p[0], res.y[0])
    # rms is of the noise-free plant output
    np.testing.assert_allclose(res.rms, jax.vmap(lambda u: problem.rms(plant(u)))(res.u), rtol=1e-12)
    assert float(jnp.abs(res.y[0] - plant(problem.target)).max()) > 0  # noise was added


def test_policy_step_by_step_equals_run(nonlinear_system):
    problem, plant, model = nonlinear_system
    key = jax.random.key(3)
    res = _run_noisy(problem, plant, model, key)
    policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(1.0, 0.5))
    keys = jax.random.split(key, K + 1)
    experiment = lambda u, k: plant(u) + 2e-6 * jax.random.normal(k, u.shape)
    u0 = policy.first_input(problem.target)
    y = experiment(u0, keys[0])
    state = policy.init(u0, y)
    for k in range(K):
        state, _info = policy.step(state, y)
        np.testing.assert_allclose(policy.input(state), res.u[k + 1], rtol=1e-9, atol=1e-12)
        y = experiment(policy.input(state), keys[k + 1])
    assert int(state.k) == K


def test_vmap_over_keys_equals_separate_runs(nonlinear_system):
    problem, plant, model = nonlinear_system
    keys = jax.random.split(jax.random.key(1), 3)
    batch = jax.jit(jax.vmap(lambda k: _run_noisy(problem, plant, model, k)))(keys)
    for i in range(3):
        single = _run_noisy(problem, plant, model, keys[i])
        np.testing.assert_allclose(batch.u[i], single.u, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(batch.rms[i], single.rms, rtol=1e-7)


def test_vmap_over_c_and_weights_equals_separate_runs(nonlinear_system):
    problem, plant, model = nonlinear_system
    key = jax.random.key(2)
    cs = jnp.array([0.2, 0.5, 0.9])
    batch = jax.vmap(lambda c: _run_noisy(problem, plant, model, key, c=c))(cs)
    for i, c in enumerate(cs):
        single = _run_noisy(problem, plant, model, key, c=float(c))
        np.testing.assert_allclose(batch.u[i], single.u, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(batch.eta[i], single.eta, rtol=1e-12)

    def with_weight(ra):
        prob = jaxilc.TrackingProblem(problem.target, problem.dt, Ra=ra, a_max=problem.a_max)
        return jaxilc.run(jaxilc.SQPILC(prob, model), plant, prob.target, 2).rms

    ras = jnp.array([1e-3, 1e-1])
    batched = jax.vmap(with_weight)(ras)
    np.testing.assert_allclose(batched[1], with_weight(1e-1), rtol=1e-7)
    assert not np.allclose(batched[0], batched[1])


def test_state_freezes_once_the_step_is_below_tol(linear_system):
    problem, plant, _, _ = linear_system
    policy = jaxilc.SQPILC(problem, plant, step_size=1.0, tol=1e-9)
    res = jaxilc.run(policy, plant, problem.target, 4)
    status = np.asarray(res.status)
    # exact model, eta = 1: step 1 solves the problem, step 2 is ~0 and triggers the freeze
    assert list(status[:2]) == [jaxilc.Status.SOLVED] * 2
    assert list(status[2:]) == [jaxilc.Status.CONVERGED] * 2
    np.testing.assert_array_equal(res.u[2], res.u[4])
    assert float(res.step_norm[-1]) == 0.0


def test_failed_experiment_keeps_state_and_spares_the_batch(nonlinear_system):
    problem, plant, model = nonlinear_system

    def flaky(u, broken):
        y = plant(u)
        return jnp.where(broken & (jnp.abs(u[0, 0] - problem.target[0, 0]) > 0), jnp.nan, y)

    def one(broken):  # the start as given: the flaky plant fails wherever u[0, 0] moved
        policy = jaxilc.SQPILC(problem, model, feasible_start=False)
        return jaxilc.run(policy, lambda u: flaky(u, broken), problem.target, 3)

    batch = jax.vmap(one)(jnp.array([False, True]))
    good = one(jnp.array(False))
    np.testing.assert_allclose(batch.u[0], good.u, rtol=1e-8, atol=1e-12)
    assert np.all(np.asarray(batch.status[0]) == jaxilc.Status.SOLVED)
    # the broken member took its first step, then every measurement failed: it stays put
    assert int(batch.status[1, 0]) == jaxilc.Status.SOLVED
    assert np.all(np.asarray(batch.status[1, 1:]) == jaxilc.Status.BAD_MEASUREMENT)
    np.testing.assert_array_equal(batch.u[1, 1], batch.u[1, 3])
    assert np.all(np.isfinite(np.asarray(batch.u[1])))


def test_infeasible_qp_rejects_the_step(linear_system):
    problem, _plant, _, _ = linear_system
    # the model claims the output cannot move, the data puts it outside the workspace
    policy = jaxilc.SQPILC(problem, lambda u: 0.0 * u)
    state = policy.init(problem.target, problem.target)
    y_out = problem.target.at[:, 0].set(0.05)  # beyond the workspace at 0.03
    new, info = policy.step(state, y_out)
    assert int(info.status) == jaxilc.Status.PRIMAL_INFEASIBLE
    for a, b in zip(new, state):
        np.testing.assert_array_equal(a, b)


def test_step_does_not_retrace(linear_system):
    problem, plant, _, _ = linear_system
    traces = []

    def model(u):
        traces.append(1)
        return plant(u)

    policy = jaxilc.SQPILC(problem, model)
    state = policy.init(problem.target, plant(problem.target))
    state, _ = policy.step(state, plant(policy.input(state)))
    n = len(traces)
    for _ in range(3):
        state, _ = policy.step(state, plant(policy.input(state)))
    assert len(traces) == n


def test_jacobian_modes_agree(nonlinear_system):
    problem, plant, model = nonlinear_system
    u = problem.target
    F_fwd = jaxilc.model_jacobian(model, u, "fwd")
    F_rev = jaxilc.model_jacobian(model, u, "rev")
    np.testing.assert_allclose(F_fwd, F_rev, rtol=1e-10, atol=1e-14)
    assert F_fwd.shape == (u.size, u.size)
    runs = [
        jaxilc.run(jaxilc.SQPILC(problem, model, jacobian=j), plant, u, 2).u
        for j in ("fwd", "rev", lambda v: jaxilc.model_jacobian(model, v))
    ]
    for r in runs[1:]:
        np.testing.assert_allclose(r, runs[0], rtol=1e-8, atol=1e-13)


def test_exact_hessian(linear_system, nonlinear_system):
    # linear model: the curvature term vanishes, so "exact" equals "zero"
    problem, plant, _, _ = linear_system
    a, b = (jaxilc.run(jaxilc.SQPILC(problem, plant, hessian=h), plant, problem.target, 3).u for h in ("zero", "exact"))
    np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-12)
    # nonlinear model: it runs, and the projection gives a PSD matrix closest to the input
    problem, plant, model = nonlinear_system
    res = jaxilc.run(jaxilc.SQPILC(problem, model, hessian="exact"), plant, problem.target, 3)
    assert np.all(np.asarray(res.status) == jaxilc.Status.SOLVED)
    assert float(res.rms[-1]) < float(res.rms[0])
    M = jnp.array([[2.0, 0.0], [0.0, -1.0]])
    np.testing.assert_allclose(psd_clip(M), [[2.0, 0.0], [0.0, 0.0]], atol=1e-15)


def test_nested_vmap_over_keys_and_c(nonlinear_system):
    """Two vmapped axes reach the solver as one batch with two leading dimensions."""
    problem, plant, model = nonlinear_system
    keys = jax.random.split(jax.random.key(5), 2)
    cs = jnp.array([0.3, 0.8])
    grid = jax.jit(jax.vmap(jax.vmap(lambda k, c: _run_noisy(problem, plant, model, k, c=c).rms, (0, None)), (None, 0)))
    rms = grid(keys, cs)
    assert rms.shape == (2, 2, K + 1)
    np.testing.assert_allclose(rms[1, 0], _run_noisy(problem, plant, model, keys[0], c=0.8).rms, rtol=1e-7)


def test_progress_bars_count_every_step_of_a_run_and_a_study(linear_system, capsys):
    problem, plant, G, _ = linear_system
    policy = jaxilc.GradientILC(problem, plant, gain=1e-7, jacobian=G)  # the bar is the loop's, whatever the policy
    quiet = jaxilc.run(policy, plant, problem.target, 3)
    shown = jaxilc.run(policy, plant, problem.target, 3, progress=True)
    np.testing.assert_array_equal(shown.u, quiet.u)
    over = (lambda p: p.gain, np.array([1e-7, 2e-7]))
    jaxilc.study(policy, plant, problem.target, iterations=3, realizations=2, over=over, progress=True)
    jaxilc.study(policy, plant, problem.target, iterations=3, realizations=2, over=over, width=3, progress=True)
    err = capsys.readouterr().err
    # 3 steps; 2 values x 2 realizations x 3 steps; the same in chunks of 3 members (6 with the padding)
    assert "run: 100%" in err and "3/3" in err and "12/12" in err and "18/18" in err
    assert "13/12" not in err
