"""The QP pieces: full = condensed, scaling changes nothing, ProxSuite against a second solver."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxilc
from jaxilc._qp import build_condensed, build_full, step_from_condensed, step_from_full


def _setting(linear_system, seed=0):
    problem, plant, _G, _c = linear_system
    rng = np.random.default_rng(seed)
    u = problem.target + 1e-3 * jnp.asarray(rng.standard_normal(problem.target.shape))
    p = plant(u) + 1e-4 * jnp.asarray(rng.standard_normal(problem.target.shape))
    y = plant(u)
    F = jaxilc.model_jacobian(plant, u)
    R, _ = problem.cost_hessian(2)
    return problem, u, p, y, F, R


def _kkt_residual(qp, sol):
    P, q, A, b, C, l, u, _lb, _ub = (np.asarray(a) for a in qp)
    x, y, z, zb = (np.asarray(a) for a in sol)
    stat = P @ x + q + A.T @ y + C.T @ z + zb
    scale = 1.0 + np.abs(q).max()
    bound = 1.0 + np.where(np.isfinite(u), np.abs(u), 0.0) + np.where(np.isfinite(l), np.abs(l), 0.0)
    prim = (np.maximum(C @ x - u, l - C @ x) / bound).max(initial=0.0)
    return np.abs(stat).max() / scale, np.abs(A @ x - b).max(initial=0.0), prim


def test_builders_have_fixed_shapes_and_jit(linear_system):
    problem, u, p, y, F, R = _setting(linear_system)
    full = jax.jit(build_full, static_argnums=0)(problem, u, p, y, F, R)
    cond = build_condensed(problem, u, p, y, F, R)
    n_u = u.size
    n_rows = sum((problem.n_samples - o) * 2 for o in (1, 2, 3))
    assert full.P.shape == (2 * n_u, 2 * n_u) and full.A.shape == (n_u, 2 * n_u)
    assert full.C.shape == (n_rows, 2 * n_u)
    assert cond.P.shape == (n_u, n_u) and cond.A.shape == (0, n_u)
    assert cond.C.shape == (n_rows + n_u, n_u)


@pytest.mark.parametrize("backend", ["proxsuite", "proxqp"])
def test_condensed_and_full_give_the_same_step(linear_system, backend):
    problem, u, p, y, F, R = _setting(linear_system)
    solver = jaxilc.QPSolver(backend=backend, eps_abs=1e-10)
    steps = []
    for build in (build_full, build_condensed):
        qp = build(problem, u, p, y, F, R)
        scaled, s = jaxilc.qp.ruiz_equilibrate(qp)
        sol, status, _ = jaxilc.qp.solve_qp(scaled, solver)
        assert int(status) == jaxilc.Status.SOLVED
        sol = jaxilc.qp.unscale_solution(sol, s)
        if build is build_full:
            steps.append(step_from_full(problem, sol, u.size))
        else:
            steps.append(step_from_condensed(problem, sol, u, p, y, F))
    full, cond = steps
    assert np.abs(np.asarray(full.sigma)).max() > 0, "some constraint should be active"
    for a, b in zip(full[:3], cond[:3]):  # du, dp, lam
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6 * np.abs(np.asarray(a)).max())
    # limit multipliers need not be unique (v, a, j rows active together); their force
    # Gᵀσ on Δu is, so compare that
    n_lim = full.sigma.shape[0] - u.size
    G = build_condensed(problem, u, p, y, F, R).C[:n_lim]
    force = [np.asarray(G.T @ s.sigma[:n_lim]) for s in (full, cond)]
    np.testing.assert_allclose(force[0], force[1], rtol=1e-6, atol=1e-6 * np.abs(force[0]).max())
    np.testing.assert_allclose(full.sigma[n_lim:], cond.sigma[n_lim:], atol=1e-6 * np.abs(force[0]).max())


def test_scaling_changes_nothing_but_the_path(linear_system):
    problem, u, p, y, F, R = _setting(linear_system, seed=1)
    qp = build_condensed(problem, u, p, y, F, R)
    scaled, s = jaxilc.qp.ruiz_equilibrate(qp)
    # equilibrated: every column of [P; C] (cost factor aside) and every row of C has
    # infinity norm within a factor 2 of one, where the raw problem spans six decades
    kkt = np.vstack([np.asarray(scaled.P) / float(s.c), np.asarray(scaled.C)])
    raw = np.vstack([np.asarray(qp.P), np.asarray(qp.C)])
    assert np.abs(raw).max(0).max() / np.abs(np.asarray(qp.C)).max(1).min() > 1e6
    for norms in (np.abs(kkt).max(0), np.abs(np.asarray(scaled.C)).max(1)):
        assert 0.5 < norms.min() and norms.max() < 2.0
    solver = jaxilc.QPSolver("proxsuite", eps_abs=1e-11, max_iter=100_000, warm_start=False)
    sol_s, st_s, _it_s = jaxilc.qp.solve_qp(scaled, solver)
    raw_solver = jaxilc.QPSolver("proxsuite", eps_abs=1e-7, max_iter=100_000, warm_start=False, scaling=False)
    sol_u, st_u, _it_u = jaxilc.qp.solve_qp(qp, raw_solver)
    assert int(st_s) == int(st_u) == jaxilc.Status.SOLVED
    x_s = jaxilc.qp.unscale_solution(sol_s, s).x
    np.testing.assert_allclose(x_s, sol_u.x, rtol=1e-5, atol=1e-5 * float(jnp.abs(x_s).max()))
    stat, _, prim = _kkt_residual(qp, jaxilc.qp.unscale_solution(sol_s, s))
    assert stat < 1e-8 and prim < 1e-9


@pytest.mark.parametrize("backend", ["proxsuite", "clarabel", "active_set"])
def test_solve_qp_hands_the_solver_the_equilibrated_qp_when_scaling(linear_system, monkeypatch, backend):
    problem, u, p, y, F, R = _setting(linear_system, seed=3)
    qp = build_condensed(problem, u, p, y, F, R)
    from jaxilc._solver import _active_set, _proxsuite, _qpsolvers

    # an iteration limit no other test uses: a program of its own, traced with the spy
    unique = {"max_iter": 9_973, "eps_abs": 1e-10 if backend != "active_set" else None}
    seen = []
    if backend == "active_set":  # runs inside XLA: record the rows it runs on from there
        original = _active_set.solve

        def spy(qp, *a, **k):
            jax.debug.callback(lambda C: seen.append(jaxilc.qp.QP(*[None] * 4, C, *[None] * 4)), qp.C)
            return original(qp, *a, **k)

        monkeypatch.setattr(_active_set, "solve", spy)
    else:
        module = _proxsuite if backend == "proxsuite" else _qpsolvers
        original = module.solve
        # the host module is looked up at call time, so a callback still in flight from an
        # earlier test may land here: keep only the calls made with this test's own limit
        def spy(problems, warms, cfg):
            if cfg.max_iter == unique["max_iter"]:
                seen.extend(problems)
            return original(problems, warms, cfg)

        monkeypatch.setattr(module, "solve", spy)
    ref, st_ref, _ = jax.block_until_ready(
        jaxilc.qp.solve_qp(qp, jaxilc.QPSolver("clarabel", eps_abs=1e-12, scaling=False)))
    seen.clear()
    got, st, _ = jaxilc.qp.solve_qp(qp, jaxilc.QPSolver(backend, scaling=True, **unique))
    assert int(st) == int(st_ref) == jaxilc.Status.SOLVED
    row_norms = np.abs(np.asarray(seen[0].C)).max(1)
    assert np.abs(np.asarray(qp.C)).max(1).max() > 1e5 and 0.5 < row_norms.min() and row_norms.max() < 2.0
    np.testing.assert_allclose(got.x, ref.x, rtol=1e-6, atol=1e-6 * float(jnp.abs(ref.x).max()))
    seen.clear()
    jax.block_until_ready(jaxilc.qp.solve_qp(qp, jaxilc.QPSolver(backend, scaling=False, **unique)))
    np.testing.assert_array_equal(np.asarray(seen[0].C), np.asarray(qp.C))


def test_a_kept_setup_or_bands_with_scaling_is_refused(linear_system):
    problem, u, p, y, F, R = _setting(linear_system)
    qp = build_condensed(problem, u, p, y, F, R)
    from jaxilc._solver import Bands, InsideState, setup

    bands = Bands((1, 2, 3), 2, problem.dt)
    for extra in ({"bands": bands}, {"state": InsideState(setup(qp, bands), None, jnp.zeros((), jnp.int32))}):
        with pytest.raises(ValueError, match="scaling=False"):
            jaxilc.qp.solve_qp(qp, jaxilc.QPSolver("active_set", scaling=True), **extra)


def test_proxsuite_matches_clarabel(linear_system):
    problem, u, p, y, F, R = _setting(linear_system, seed=2)
    for build in (build_full, build_condensed):
        qp, s = jaxilc.qp.ruiz_equilibrate(build(problem, u, p, y, F, R))
        ref, st_ref, _ = jaxilc.qp.solve_qp(qp, jaxilc.QPSolver(backend="clarabel", eps_abs=1e-10))
        got, st, _ = jaxilc.qp.solve_qp(qp, jaxilc.QPSolver("proxsuite", eps_abs=1e-10))
        assert int(st) == int(st_ref) == jaxilc.Status.SOLVED
        x_ref, x = jaxilc.qp.unscale_solution(ref, s).x, jaxilc.qp.unscale_solution(got, s).x
        np.testing.assert_allclose(x, x_ref, rtol=1e-6, atol=1e-6 * float(jnp.abs(x_ref).max()))
        # multipliers need not be unique (v, a, j rows can be active together), so check
        # that ProxSuite's satisfy the KKT conditions rather than equal Clarabel's
        stat, eq, prim = _kkt_residual(qp, got)
        assert stat < 1e-8 and eq < 1e-8 and prim < 1e-8


def test_vmapped_solve_is_one_batched_call_equal_to_single_solves(linear_system, monkeypatch):
    problem, u, p, y, F, R = _setting(linear_system)
    qps = [jaxilc.qp.ruiz_equilibrate(build_condensed(problem, u, p + d, y, F, R))[0] for d in (0.0, 1e-4, -1e-4)]
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *qps)
    from jaxilc._solver import _host

    calls = []
    original = _host._host_solve
    monkeypatch.setattr(_host, "_host_solve", lambda *a: calls.append(1) or original(*a))
    solver = jaxilc.QPSolver("proxsuite", eps_abs=1e-10)
    batch, status, _ = jax.vmap(lambda q: jaxilc.qp.solve_qp(q, solver))(stacked)
    assert len(calls) == 1
    for i, qp in enumerate(qps):
        single, _, _ = jaxilc.qp.solve_qp(qp, solver)
        np.testing.assert_allclose(batch.x[i], single.x, rtol=1e-7, atol=1e-9)
    assert np.all(np.asarray(status) == 0)


def test_infeasible_qp_is_reported():
    qp = jaxilc.qp.QP(
        P=jnp.eye(2), q=jnp.zeros(2), A=jnp.zeros((0, 2)), b=jnp.zeros(0),
        C=jnp.array([[1.0, 0.0], [1.0, 0.0]]), l=jnp.array([1.0, -jnp.inf]), u=jnp.array([jnp.inf, -1.0]),
        lb=jnp.full(2, -jnp.inf), ub=jnp.full(2, jnp.inf),
    )
    for backend in ("proxsuite", "clarabel", "active_set"):
        _, status, _ = jaxilc.qp.solve_qp(qp, backend)
        assert int(status) != jaxilc.Status.SOLVED


@pytest.mark.parametrize("backend,equality,definite", [
    ("active_set", True, True), ("active_set", False, True), ("active_set", False, False),
    ("proxsuite", True, True)])
def test_qp_vjp_matches_finite_differences(backend, equality, definite):
    """Implicit differentiation of the KKT system, with active rows and an active box: the
    whole KKT system (with an equality), its Schur complement on P (none, P ≻ 0) and the
    fall-back to the whole system (P singular along a direction an active bound holds)."""
    rng = np.random.default_rng(3)
    n = 6
    M = rng.standard_normal((n, n))
    P = M @ M.T + np.eye(n)
    if not definite:
        P[0, :] = P[:, 0] = 0.0
    base = {
        "P": jnp.asarray(P), "q": jnp.asarray(rng.standard_normal(n)).at[0].set(-3.0 if not definite else 0.1),
        "A": jnp.asarray(rng.standard_normal((1 if equality else 0, n))), "b": jnp.array([0.3] if equality else []),
        "C": jnp.asarray(rng.standard_normal((3, n))), "l": jnp.full(3, -0.2), "u": jnp.full(3, 0.2),
        "lb": jnp.full(n, -0.5), "ub": jnp.full(n, 0.25),
    }
    solver = jaxilc.QPSolver(backend, eps_abs=1e-11 if backend == "active_set" else 1e-12)
    weights = jnp.asarray(rng.standard_normal(n))

    @jax.jit
    def loss(theta):
        qp = jaxilc.qp.QP(**{**base, "q": base["q"] + theta[:n], "b": base["b"] + theta[n:n + base["b"].size],
                          "u": base["u"] + theta[n + 1:n + 4], "P": base["P"] * (1 + theta[-1])})
        sol, _, _ = jaxilc.qp.solve_qp(qp, solver)
        return jnp.vdot(weights, sol.x) + 0.1 * jnp.sum(sol.y)

    theta = jnp.zeros(n + 5)
    sol, status, _ = jaxilc.qp.solve_qp(jaxilc.qp.QP(**base), solver)
    assert int(status) == jaxilc.Status.SOLVED
    assert np.sum(np.abs(np.asarray(jnp.concatenate([sol.z, sol.z_box]))) > 1e-8) >= 2
    grad = jax.grad(loss)(theta)
    h = 1e-6
    fd = [(loss(theta.at[i].add(h)) - loss(theta.at[i].add(-h))) / (2 * h) for i in range(theta.size)]
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-6)
