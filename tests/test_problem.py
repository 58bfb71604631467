import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxilc
from jaxilc._problem import difference_adjoint, difference_matrix


def _random(shape, seed):
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape))


def test_difference_operators_match_finite_differences(linear_system):
    problem = linear_system[0]
    u = _random((problem.n_samples, 2), 0)
    for order in (1, 2, 3):
        D = problem.difference_operator(order, 2)
        assert D.shape == ((problem.n_samples - order) * 2, problem.n_samples * 2)
        expected = np.diff(np.asarray(u), n=order, axis=0) / problem.dt**order
        np.testing.assert_allclose(D @ np.asarray(u).ravel(), expected.ravel(), rtol=1e-12)
        np.testing.assert_allclose(problem.difference(u, order), expected, rtol=1e-12)


def test_difference_adjoint_is_the_transposed_matrix():
    w = _random((17, 3), 5)
    for order in (1, 2, 3):
        D = np.asarray(difference_matrix(17 + order, order, 0.1))
        np.testing.assert_allclose(difference_adjoint(w, order, 0.1), D.T @ np.asarray(w), rtol=1e-12, atol=1e-9)


def test_difference_matrix_on_polynomials():
    # the n-th difference of t^n / n! with step dt is exactly 1
    dt = 0.1
    t = np.arange(10) * dt
    np.testing.assert_allclose(difference_matrix(10, 2, dt) @ (t**2 / 2), 1.0, rtol=1e-10)
    np.testing.assert_allclose(difference_matrix(10, 3, dt) @ (t**3 / 6), 1.0, rtol=1e-9)


def test_cost_gradient_and_hessian_match_autodiff():
    target = _random((12, 2), 1)
    Qa = np.array([[2.0, 0.3], [0.3, 1.0]])
    problem = jaxilc.TrackingProblem(target, 0.05, Qa=Qa, Ra=[0.5, 2.0])
    u, p = _random((12, 2), 2), _random((12, 2), 3)
    g_u, g_p = problem.cost_gradient(u, p)
    ref_u, ref_p = jax.grad(problem.cost, argnums=(0, 1))(u, p)
    np.testing.assert_allclose(g_u, ref_u, rtol=1e-10)
    np.testing.assert_allclose(g_p, ref_p, rtol=1e-10)
    R, Q = problem.cost_hessian(2)
    flat = lambda f: lambda x: f(x.reshape(12, 2))
    np.testing.assert_allclose(R, jax.hessian(flat(lambda uu: problem.cost(uu, p)))(u.ravel()), rtol=1e-9)
    np.testing.assert_allclose(Q, jax.hessian(flat(lambda pp: problem.cost(u, pp)))(p.ravel()), rtol=1e-9)


def test_rms_definition():
    target = jnp.zeros((4, 2))
    problem = jaxilc.TrackingProblem(target, 0.1)
    y = jnp.array([[3.0, 4.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(problem.rms(y), np.sqrt(25.0 / 4))


def test_problem_is_a_pytree_and_weights_can_be_traced(linear_system):
    problem = linear_system[0]
    leaves, tree = jax.tree_util.tree_flatten(problem)
    again = jax.tree_util.tree_unflatten(tree, leaves)
    assert again.dt == problem.dt and again.limits()[0][0] == 1

    def cost_for(qa):
        prob = jaxilc.TrackingProblem(problem.target, problem.dt, Qa=qa)
        return prob.cost(problem.target, problem.target + 1.0)

    costs = jax.vmap(cost_for)(jnp.array([1.0, 2.0, 3.0]))
    # the tracking term is Qa * N * m = 48 Qa; the input term does not depend on Qa
    np.testing.assert_allclose(np.diff(costs), [48.0, 48.0], rtol=1e-12)


def test_constraint_violation(linear_system):
    problem = linear_system[0]
    rest = jnp.zeros_like(problem.target)
    assert float(problem.constraint_violation(rest, problem.target)) <= 0
    # a 1 mm step in one sample: |du/dt| = 0.1 m/s is within v_max, the acceleration is not
    np.testing.assert_allclose(problem.constraint_violation(rest.at[5, 0].set(1e-3)), 1e-3 / 0.01**3 * 3 - 100.0)
    assert float(problem.constraint_violation(rest, rest.at[3, 1].set(0.05))) == 0.05 - 0.03


def test_workspace_per_sample_is_a_tube_the_solution_stays_in():
    # a box per sample (a tube around the target): the QP's bounds follow it sample by
    # sample, a one-step solve on a linear plant lands inside it, and the checks name the shape
    import jaxilc

    N = 40
    t = jnp.linspace(0.0, 1.0, N)
    target = jnp.stack([jnp.sin(3 * t), jnp.cos(2 * t)], axis=1)
    d = 0.05 * (1.0 + t)[:, None] * jnp.ones((1, 2))
    prob = jaxilc.TrackingProblem(target, 0.05, Qa=0.0, Ra=1.0, a_max=5.0, workspace=(target - d, target + d))
    assert prob.workspace[0].shape == (N, 2)
    plant = lambda u: 0.5 * u
    policy = jaxilc.SQPILC(prob, plant, step_size=1.0, solver="proxsuite")
    res = jaxilc.run(policy, plant, 2.0 * target, 2)
    y = np.asarray(plant(res.u[-1]))
    assert np.all(np.abs(y - np.asarray(target)) <= np.asarray(d) + 1e-6)
    assert np.abs(y - np.asarray(target)).max() > 0.5 * float(d.min())  # the tube binds somewhere
    assert float(prob.constraint_violation(res.u[-1], jnp.asarray(y))) <= 1e-6
    # the same per-sample box everywhere equals the (m,) box
    same = jaxilc.TrackingProblem(target, 0.05, workspace=(jnp.full((N, 2), -3.0), jnp.full((N, 2), 3.0)))
    box = jaxilc.TrackingProblem(target, 0.05, workspace=(-3.0, 3.0))
    u = 0.9 * target
    np.testing.assert_allclose(same.constraint_violation(u, 4 * u), box.constraint_violation(u, 4 * u))
    with pytest.raises(ValueError, match=r"workspace lower has shape \(3, 2\)"):
        jaxilc.TrackingProblem(target, 0.05, workspace=(jnp.zeros((3, 2)), 1.0))
    with pytest.raises(ValueError, match="inverted at sample 0"):
        jaxilc.TrackingProblem(target, 0.05, workspace=(target + d, target - d))
