"""The exact properties of SQP-ILC on a linear plant with an exact model (DESIGN.md §1)."""

import jax.numpy as jnp
import numpy as np
import pytest
import qpsolvers
from conftest import DT

import jaxilc


def reference_optimum(problem, G, c):
    """The constrained optimum of the original problem, built here independently and solved
    with Clarabel: min ||Gu + c - Ξ||²_Qa + ||∂²u||²_Ra under the limits and the workspace."""
    N = problem.n_samples
    xi = np.asarray(problem.target).ravel()
    Q = np.kron(np.eye(N), np.asarray(problem.Qa))
    D = lambda n: np.kron(np.diff(np.eye(N), n, axis=0) / DT**n, np.eye(2))
    Ra = np.kron(np.eye(N - 2), float(problem.Ra) * np.eye(2))
    P = 2 * (G.T @ Q @ G + D(2).T @ Ra @ D(2))
    q = 2 * G.T @ Q @ (c - xi)
    rows, h = [], []
    for n, lim in ((1, problem.v_max), (2, problem.a_max), (3, problem.j_max)):
        rows += [D(n), -D(n)]
        h += [np.full((N - n) * 2, float(lim))] * 2
    lo, hi = (float(b[0]) for b in problem.workspace)
    rows += [G, -G]
    h += [hi - c, c - lo]
    u = qpsolvers.solve_qp(P, q, np.vstack(rows), np.concatenate(h), solver="clarabel",
                           tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    active = np.vstack(rows) @ u - np.concatenate(h) > -1e-9 * np.abs(np.concatenate(h))
    return u.reshape(N, 2), int(active.sum())


@pytest.mark.parametrize("formulation", ["condensed", "full"])
def test_one_step_lands_on_the_constrained_optimum(linear_system, formulation):
    problem, plant, G, c = linear_system
    u_star, n_active = reference_optimum(problem, G, c)
    assert n_active > 0, "the test needs active constraints"
    policy = jaxilc.SQPILC(problem, plant, step_size=1.0, formulation=formulation)
    result = jaxilc.run(policy, plant, problem.target, 1)
    assert int(result.status[0]) == jaxilc.Status.SOLVED
    scale = np.abs(u_star).max()
    np.testing.assert_allclose(result.u[1], u_star, atol=1e-7 * scale)


def test_error_contracts_by_one_minus_eta(linear_system):
    problem, plant, G, c = linear_system
    u_star, _ = reference_optimum(problem, G, c)
    schedule = jaxilc.power_decay(0.8, 0.5)
    policy = jaxilc.SQPILC(problem, plant, step_size=schedule)
    K = 6
    result = jaxilc.run(policy, plant, problem.target, K)
    err = np.asarray(result.u) - u_star
    for k in range(K):
        eta = float(schedule(k + 1))
        np.testing.assert_allclose(result.eta[k], eta)
        np.testing.assert_allclose(err[k + 1], (1 - eta) * err[k], atol=1e-7 * np.abs(u_star).max())


def test_iterates_stay_feasible_from_a_feasible_start(nonlinear_system):
    problem, plant, model = nonlinear_system
    u0 = jnp.zeros_like(problem.target)  # at rest: inside every limit
    assert float(problem.constraint_violation(u0)) <= 0
    policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(0.9, 0.3))
    result = jaxilc.run(policy, plant, u0, 6)
    assert np.all(np.asarray(result.status) == jaxilc.Status.SOLVED)
    limits = [float(problem.a_max), float(problem.j_max)]
    for u in result.u:
        viol = float(problem.constraint_violation(u))
        assert viol <= 1e-7 * max(limits), viol
    # the limits do bind along the way
    for order, lim in ((2, limits[0]), (3, limits[1])):
        assert max(float(jnp.abs(problem.difference(u, order)).max()) for u in result.u) > 0.99 * lim
    assert result.rms[-1] < 0.2 * result.rms[0]


def test_a_constant_jacobian_and_unit_steps_are_constrained_lifted_qp_ilc(linear_system):
    # the linear special case: with the fixed lifted model G and eta = 1, each trial solves
    # min ||y_k + G (u - u_k) - Ξ||²_Qa + ||∂²u||²_Ra under the limits, on a plant G is not
    problem, _, G, c = linear_system
    from conftest import lifted_matrix

    G_true = lifted_matrix(tau=3.0, cross=0.1, seed=1)

    def plant(u):
        return (G_true @ u.ravel() + c).reshape(u.shape)

    policy = jaxilc.SQPILC(problem, lambda u: (G @ u.ravel()).reshape(u.shape), jacobian=G, step_size=1.0)
    result = jaxilc.run(policy, plant, problem.target, 3)
    assert np.all(np.asarray(result.status) == jaxilc.Status.SOLVED)
    for k in range(3):
        offset = np.asarray(result.y[k]).ravel() - G @ np.asarray(result.u[k]).ravel()
        u_next, _ = reference_optimum(problem, G, offset)
        np.testing.assert_allclose(result.u[k + 1], u_next, atol=1e-7 * np.abs(u_next).max())


def reference_projection(problem, u0):
    """argmin ||v - u0||² under the v/a/j limits, built independently and solved by Clarabel."""
    N, m_u = u0.shape
    D = lambda n: np.kron(np.diff(np.eye(N), n, axis=0) / DT**n, np.eye(m_u))
    rows, h = [], []
    for n, lim in problem.limits():
        rows += [D(n), -D(n)]
        h += [np.full((N - n) * m_u, float(lim))] * 2
    v = qpsolvers.solve_qp(np.eye(N * m_u), -np.asarray(u0).ravel(), np.vstack(rows), np.concatenate(h),
                           solver="clarabel", tol_gap_abs=1e-13, tol_gap_rel=1e-13, tol_feas=1e-13)
    return v.reshape(N, m_u)


def test_every_applied_input_meets_the_limits_from_an_infeasible_start_at_small_steps(nonlinear_system):
    """From a start 57 % over the acceleration limit, with eta0 = 0.3: the first input is
    the projection of u0 onto the limits (Clarabel's), and every later input meets them
    (limit_excess reports it); without feasible_start every input of the run breaks a
    limit, and limit_excess says by how much."""
    problem, plant, model = nonlinear_system
    N = problem.n_samples
    t = np.arange(N)[:, None] * DT
    u0 = jnp.asarray(np.hstack([2.5e-3 * np.sin(2 * np.pi * 4 * t), 2.5e-3 * np.cos(2 * np.pi * 4 * t)]))
    assert float(problem.limit_excess(u0)) > 0.5
    steps = jaxilc.power_decay(0.3, 0.5)
    policy = jaxilc.SQPILC(problem, model, step_size=steps)
    np.testing.assert_allclose(policy.first_input(u0), reference_projection(problem, u0), rtol=0,
                               atol=1e-7 * float(jnp.abs(u0).max()))
    result = jaxilc.run(policy, plant, u0, 8)
    assert np.all(np.asarray(result.status) == jaxilc.Status.SOLVED)
    np.testing.assert_allclose(result.u[0], policy.first_input(u0))
    assert float(np.max(result.limit_excess)) < 1e-9
    loose = jaxilc.SQPILC(problem, model, step_size=steps, feasible_start=False)
    broken = jaxilc.run(loose, plant, u0, 8)
    np.testing.assert_allclose(broken.u[0], u0)
    assert np.all(np.asarray(broken.limit_excess) > 1e-3)
    for u, excess in zip(broken.u, broken.limit_excess):
        np.testing.assert_allclose(excess, problem.limit_excess(u))
        assert float(problem.constraint_violation(u)) > 0
    # one experiment at a time: init warns about an infeasible u0, StepInfo reports the excess
    with pytest.warns(UserWarning, match="first_input"):
        state = policy.init(u0, plant(u0))
    state, info = policy.step(state, plant(u0))
    np.testing.assert_allclose(info.limit_excess, problem.limit_excess(policy.input(state)))
    assert float(info.limit_excess) > 1e-3
