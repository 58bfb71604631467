"""The classic ILC laws against their theory: minimisers, error recursions, convergence
conditions; through run, study (swept over a gain) and step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxilc


def test_norm_optimal_step_is_the_least_squares_minimiser(nonlinear_system):
    problem, plant, model = nonlinear_system
    s, r = 1e5, 3e5  # both of the order of F^T Q F (lambda_max 3e6), so each term counts
    policy = jaxilc.NormOptimalILC(problem, model, input_change_weight=s, input_weight=r)
    u = problem.target
    y = plant(u)
    state, info = policy.update(policy.init(u, y), y)
    # the same cost as one stacked least-squares problem, solved by SVD
    F = np.asarray(jaxilc.model_jacobian(model, u))
    q = np.sqrt(float(problem.Qa[0, 0]))
    e = np.asarray(problem.target - y).ravel()
    A = np.vstack([q * F, np.sqrt(s) * np.eye(u.size), np.sqrt(r) * np.eye(u.size)])
    b = np.concatenate([q * e, np.zeros(u.size), -np.sqrt(r) * np.asarray(u).ravel()])
    du = np.linalg.lstsq(A, b, rcond=None)[0]
    np.testing.assert_allclose(np.asarray(info.du).ravel(), du, rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(state.u, u + du.reshape(u.shape), rtol=1e-12, atol=1e-15)
    assert info.status == jaxilc.Status.SOLVED and float(jnp.max(jnp.abs(info.dp))) == 0.0


def test_lifted_gain_is_the_top_eigenvalue_of_the_weighted_model_and_names_its_input(nonlinear_system):
    problem, _, model = nonlinear_system
    u = 0.5 * problem.target
    F = np.asarray(jaxilc.model_jacobian(model, u))
    Q = np.kron(np.eye(problem.n_samples), np.asarray(problem.Qa))
    np.testing.assert_allclose(jaxilc.lifted_gain(problem, model, u), np.linalg.eigvalsh(F.T @ Q @ F).max(), rtol=1e-10)
    with pytest.raises(ValueError, match="u has .* pass u.T"):
        jaxilc.lifted_gain(problem, model, u.T)


def test_norm_optimal_error_recursion_and_monotone_decrease(linear_system):
    problem, plant, G, _ = linear_system
    weights = np.array([1e5, 4e5])  # a contraction of a few per trial: small s lands at round-off at once
    policy = jaxilc.NormOptimalILC(problem, plant, input_change_weight=weights[0], jacobian=G)
    swept = jaxilc.study(policy, plant, problem.target, iterations=5, realizations=1, noise_std=0.0,
                         over=(lambda p: p.input_change_weight, weights))
    Q = float(problem.Qa[0, 0]) * np.eye(G.shape[0])
    for i, s in enumerate(weights):
        e = np.stack([np.asarray(problem.target - plant(u)).ravel() for u in swept.result.u[i, 0]])
        step = np.linalg.inv(np.eye(G.shape[0]) + G @ G.T @ Q / s)
        for k in range(5):
            np.testing.assert_allclose(e[k + 1], step @ e[k], rtol=1e-7, atol=1e-12 * np.abs(e[k]).max())
        assert np.all(np.diff(swept.result.rms[i, 0]) < 0)


def test_gradient_ilc_converges_below_two_over_lambda_max_and_diverges_above(linear_system):
    problem, plant, G, _ = linear_system
    Q = float(problem.Qa[0, 0])
    lam = np.linalg.eigvalsh(Q * G.T @ G).max()
    # the relative gain alpha = beta * lifted_gain: monotone below 2, growing above
    scale = jaxilc.lifted_gain(problem, plant, problem.target)
    np.testing.assert_allclose(scale, lam, rtol=1e-10)
    np.testing.assert_allclose(jaxilc.lifted_gain(problem, plant, problem.target, jacobian=G), lam, rtol=1e-12)
    betas = np.array([0.5, 1.9, 2.1]) / float(scale)
    policy = jaxilc.GradientILC(problem, plant, gain=betas[0])
    res = jaxilc.study(policy, plant, problem.target, iterations=60, realizations=1, noise_std=0.0,
                       over=(lambda p: p.gain, betas))
    rms = res.result.rms[:, 0]
    assert np.all(np.diff(rms[0]) < 0) and np.all(np.diff(rms[1]) < 0)
    assert rms[2, -1] > 10 * rms[2, 0]
    # the exact recursion e_{k+1} = (I - beta G G^T Q) e_k, and the adjoint path equals the matrix one
    e = np.stack([np.asarray(problem.target - plant(u)).ravel() for u in res.result.u[0, 0, :4]])
    M = np.eye(G.shape[0]) - betas[0] * Q * G @ G.T
    for k in range(3):
        np.testing.assert_allclose(e[k + 1], M @ e[k], rtol=1e-7, atol=1e-12 * np.abs(e[k]).max())
    with_matrix = jaxilc.run(jaxilc.GradientILC(problem, plant, gain=betas[0], jacobian=G), plant, problem.target, 3)
    np.testing.assert_allclose(with_matrix.u, res.result.u[0, 0, :4], rtol=1e-10, atol=1e-15)


def test_heuristic_law_follows_the_norm_and_the_spectral_radius_of_its_error_map(linear_system):
    problem, plant, G, _ = linear_system
    policy = jaxilc.HeuristicILC(problem, kp=1.0, lead=0)
    n = G.shape[0]
    L = np.asarray(jax.jacfwd(lambda e: policy.learning(e.reshape(problem.target.shape)).ravel())(jnp.zeros(n)))
    np.testing.assert_allclose(L, np.eye(n))  # kp = 1, kd = 0, no lead: the identity
    # M(kp) = I - kp G: pick, by the theory, a gain of each kind on a fine grid
    grid = np.linspace(0.01, 4.0, 400)
    norm = np.array([np.linalg.norm(np.eye(n) - k * G, 2) for k in grid])
    rho = np.array([np.abs(np.linalg.eigvals(np.eye(n) - k * G)).max() for k in grid])
    monotone = grid[norm < 0.99][0]
    transient = grid[(rho < 0.9) & (norm > 1.05)][0]
    diverging = grid[rho > 1.05][-1]
    gains = np.array([monotone, transient, diverging])
    res = jaxilc.study(policy, plant, problem.target, iterations=80, realizations=1, noise_std=0.0,
                       over=(lambda p: p.kp, gains))
    rms = res.result.rms[:, 0]
    assert np.all(np.diff(rms[0]) < 1e-12 * rms[0, 0])
    assert rms[1, -1] < 1e-2 * rms[1, 0]
    assert rms[2, -1] > 1e2 * rms[2, 0]
    # e_{k+1} = (I - G L) e_k exactly
    e = np.stack([np.asarray(problem.target - plant(u)).ravel() for u in res.result.u[1, 0, :4]])
    M = np.eye(n) - transient * G
    for k in range(3):
        np.testing.assert_allclose(e[k + 1], M @ e[k], rtol=1e-7, atol=1e-12 * np.abs(e[k]).max())


def test_learning_filter_lead_and_derivative(linear_system):
    problem, _, _, _ = linear_system
    N, dt = problem.n_samples, problem.dt
    e = jnp.asarray(np.random.default_rng(0).standard_normal((N, 2)))
    policy = jaxilc.HeuristicILC(problem, kp=jnp.array([2.0, 3.0]), kd=0.5, lead=2)
    ahead = np.vstack([np.asarray(e), np.zeros((3, 2))])
    want = np.array([2.0, 3.0]) * ahead[2:N + 2] + 0.5 * (ahead[2:N + 2] - ahead[1:N + 1]) / dt
    np.testing.assert_allclose(policy.learning(e), want, rtol=1e-12)


def test_q_filter_is_zero_phase_with_unit_dc_gain_and_half_power_at_its_cutoff():
    N, dt, fc = 400, 1e-3, 20.0
    problem = jaxilc.TrackingProblem(jnp.zeros((N, 1)), dt)
    policy = jaxilc.HeuristicILC(problem, kp=1.0, q_cutoff=fc)
    np.testing.assert_allclose(policy.q_filter(jnp.ones((N, 1))), 1.0, rtol=1e-12)
    pulse = jnp.zeros((N, 1)).at[N // 2].set(1.0)
    out = np.asarray(policy.q_filter(pulse))[:, 0]
    np.testing.assert_allclose(out[N // 2 - 50:N // 2], out[N // 2 + 50:N // 2:-1], rtol=1e-12)  # symmetric
    t = np.arange(N) * dt
    wave = jnp.asarray(np.sin(2 * np.pi * fc * t))[:, None]
    mid = slice(N // 4, 3 * N // 4)
    gain = np.abs(np.asarray(policy.q_filter(wave))[mid]).max()
    assert gain == pytest.approx(1 / np.sqrt(2), abs=0.01)


@pytest.mark.parametrize("make,match", [
    (lambda p, m: jaxilc.GradientILC(p, m, gain=0.0), "gain must be positive"),
    (lambda p, m: jaxilc.GradientILC(p, m, gain=jnp.ones(2)), "gain must have ndim"),
    (lambda p, m: jaxilc.GradientILC(p, m, gain=1.0, jacobian=jnp.ones((3, 3))), "jacobian has shape"),
    (lambda p, m: jaxilc.GradientILC(p.target, m, gain=1.0), "problem must be a TrackingProblem"),
    (lambda p, m: jaxilc.NormOptimalILC(p, m, input_change_weight=0.0), "input_change_weight must be positive"),
    (lambda p, m: jaxilc.NormOptimalILC(p, m, input_change_weight=1.0, input_weight=-1.0), "input_weight"),
    (lambda p, m: jaxilc.NormOptimalILC(p, 3.0, input_change_weight=1.0), "model must be a function"),
    (lambda p, m: jaxilc.HeuristicILC(p, kp=jnp.ones(3)), "kp has 3 axes"),
    (lambda p, m: jaxilc.HeuristicILC(p, kp=1.0, lead=-1), "lead must be an int"),
    (lambda p, m: jaxilc.HeuristicILC(p, kp=1.0, lead=1.5), "lead must be an int"),
    (lambda p, m: jaxilc.HeuristicILC(p, kp=1.0, q_cutoff=0.0), "q_cutoff must be positive"),
    (lambda p, m: jaxilc.HeuristicILC(p, kp=1.0, tol=-1.0), "tol must be non-negative"),
])
def test_classic_laws_reject_bad_arguments(nonlinear_system, make, match):
    problem, _, model = nonlinear_system
    with pytest.raises(ValueError, match=match):
        make(problem, model)


def test_a_heuristic_law_needs_as_many_inputs_as_outputs(linear_system):
    problem, _, _, _ = linear_system
    policy = jaxilc.HeuristicILC(problem, kp=1.0)
    with pytest.raises(ValueError, match="as many inputs as outputs"):
        policy.init(jnp.zeros((problem.n_samples, 3)), problem.target)


def test_lifted_convergence_is_the_known_input_map_and_predicts_the_run(linear_system):
    problem, plant, G, _ = linear_system
    n = G.shape[0]
    Q = float(problem.Qa[0, 0])
    beta = 1.0 / np.linalg.eigvalsh(Q * G.T @ G).max()
    check = jaxilc.lifted_convergence(jaxilc.GradientILC(problem, plant, gain=beta), G)
    np.testing.assert_allclose(check.T, np.eye(n) - beta * Q * G.T @ G, rtol=1e-10, atol=1e-12)
    heuristic = jaxilc.HeuristicILC(problem, kp=0.8, kd=1e-3, lead=1, q_cutoff=15.0)
    check = jaxilc.lifted_convergence(heuristic, G)
    eye = jnp.eye(n)
    to_traj = lambda f: jax.vmap(lambda col: f(col.reshape(problem.target.shape)).ravel(), 1, 1)(eye)
    Qf, L = np.asarray(to_traj(heuristic.q_filter)), np.asarray(to_traj(heuristic.learning))
    np.testing.assert_allclose(check.T, Qf @ (np.eye(n) - L @ G), rtol=1e-9, atol=1e-12)
    assert float(check.spectral_radius) == pytest.approx(np.abs(np.linalg.eigvals(Qf @ (np.eye(n) - L @ G))).max())
    assert float(check.norm) == pytest.approx(np.linalg.norm(Qf @ (np.eye(n) - L @ G), 2))
    # the prediction holds in a run: the distance to the fixed point shrinks by at most the norm
    res = jaxilc.run(heuristic, plant, problem.target, 30)
    u = np.asarray(res.u).reshape(31, -1)
    d = np.linalg.norm(u[1:] - u[:-1], axis=1)  # u_{k+1} - u_k = T (u_k - u_{k-1})
    assert np.all(d[1:] <= float(check.norm) * d[:-1] * (1 + 1e-9))
    with pytest.raises(ValueError, match="G has shape"):
        jaxilc.lifted_convergence(heuristic, np.ones((3, 3)))


def toeplitz_plant(n, tau=2.0, gain=0.4):
    """A time-invariant two-axis lifted plant with decoupled (symmetric) impulse-response blocks."""
    lags = np.subtract.outer(np.arange(n), np.arange(n))
    h = np.where(lags >= 0, gain * np.exp(-np.maximum(lags, 0) / tau), 0.0)
    return np.kron(h, np.diag([1.0, 0.7]))


def test_model_free_ilc_measures_the_gradient_and_equals_gradient_ilc_every_second_trial(linear_system):
    problem, _, _, _ = linear_system
    n = problem.n_samples
    G = toeplitz_plant(n)
    np.testing.assert_allclose(G.T, G[::-1, ::-1].reshape(n, 2, n, 2)[:, ::-1, :, ::-1].reshape(2 * n, 2 * n))
    c = 1e-4 * np.ones(2 * n)

    def plant(u):
        return (G @ u.ravel() + c).reshape(u.shape)

    beta = 0.5 / np.linalg.eigvalsh(float(problem.Qa[0, 0]) * G.T @ G).max()
    free = jaxilc.ModelFreeILC(problem, gain=beta, probe=1e-3)
    res = jaxilc.run(free, plant, problem.target, 8)  # 4 gradient steps, 9 experiments
    grad = jaxilc.run(jaxilc.GradientILC(problem, plant, gain=beta, jacobian=G), plant, problem.target, 4)
    np.testing.assert_allclose(res.u[::2], grad.u, rtol=1e-8, atol=1e-12 * float(np.abs(grad.u).max()))
    np.testing.assert_allclose(res.rms[::2], grad.rms, rtol=1e-8)
    assert not np.allclose(res.u[1], res.u[0])  # the probe is an experiment of its own
    # swept over its gain in a study (step by step: tests/test_contract.py)
    swept = jaxilc.study(free, plant, problem.target, iterations=8, realizations=1, noise_std=0.0,
                         over=(lambda p: p.gain, np.array([beta, 2 * beta])))
    np.testing.assert_allclose(swept.result.u[0, 0], res.u, rtol=1e-10, atol=1e-15)
    with pytest.raises(ValueError, match="probe must be positive"):
        jaxilc.ModelFreeILC(problem, gain=1.0, probe=0.0)


def test_frequency_condition_is_the_symbol_and_bounds_the_lifted_norm(linear_system):
    problem, _, _, _ = linear_system
    n, dt = problem.n_samples, problem.dt
    G = toeplitz_plant(n)
    policy = jaxilc.HeuristicILC(problem, kp=0.8, kd=2e-3, lead=0)
    cond = jaxilc.frequency_condition(policy, G, n_frequencies=256)
    # decoupled axes: the gain is max over the axes of |1 - L(w) G_a(w)|, computed here by hand
    w = 2 * np.pi * np.asarray(cond.frequency_hz) * dt
    h = 0.4 * np.exp(-np.arange(n) / 2.0)
    Gw = np.exp(-1j * np.outer(w, np.arange(n))) @ h
    Lw = 0.8 + 2e-3 * (1 - np.exp(-1j * w)) / dt
    want = np.max(np.abs(1 - Lw[:, None] * Gw[:, None] * np.array([1.0, 0.7])), axis=1)
    np.testing.assert_allclose(cond.gain, want, rtol=1e-10)
    # lead 0, no Q: the lifted map is a truncated Toeplitz operator of this symbol
    lifted = jaxilc.lifted_convergence(policy, G)
    assert float(lifted.norm) <= float(cond.worst) * (1 + 1e-9)
    np.testing.assert_allclose(policy.q_response(jnp.asarray(w)), 1.0)
    filtered = jaxilc.HeuristicILC(problem, kp=0.8, q_cutoff=20.0)
    fc = 2 * np.pi * 20.0 * dt
    assert float(filtered.q_response(jnp.asarray([fc]))[0]) == pytest.approx(1 / np.sqrt(2))
    with pytest.raises(ValueError, match="must be a HeuristicILC"):
        jaxilc.frequency_condition(jaxilc.GradientILC(problem, lambda u: u, gain=1.0), G)
    with pytest.raises(ValueError, match="n_frequencies"):
        jaxilc.frequency_condition(policy, G, n_frequencies=1)
