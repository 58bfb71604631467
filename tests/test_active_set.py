"""The in-XLA dual active-set backend against a second solver and against itself."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxilc
from jaxilc._qp import build_condensed
from jaxilc._solver import Bands, InsideState, _proxsuite, setup, solve_qp_from

CLARABEL = jaxilc.QPSolver(backend="clarabel", eps_abs=1e-11)
AS = jaxilc.QPSolver("active_set")


def kept_state(kept, working_set=None):
    """The active-set backend's state with the set-up ``kept`` (and a working set to start from)."""
    return InsideState(kept, working_set, jnp.zeros((), jnp.int32))


def from_working_set(kept):
    """A jitted solve from the working set ``ws``: ``(solution, status, iterations, next working set)``."""
    def solve(qp, ws):
        sol, status, iters, state, _ = solve_qp_from(qp, AS, state=kept_state(kept, ws))
        return sol, status, iters, state.working_set

    return jax.jit(solve)


def random_qp(seed, n=30, m=45, n_eq=2, box=True, scale=10.0):
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((n, n))
    lo, hi = -np.ones(m), np.ones(m)
    hi[::4] = np.inf
    lo[1::5] = -np.inf
    return jaxilc.qp.QP(
        P=jnp.asarray(M @ M.T + 0.1 * np.eye(n)), q=jnp.asarray(scale * rng.standard_normal(n)),
        A=jnp.asarray(rng.standard_normal((n_eq, n))), b=jnp.asarray(rng.standard_normal(n_eq)),
        C=jnp.asarray(rng.standard_normal((m, n))), l=jnp.asarray(lo), u=jnp.asarray(hi),
        lb=jnp.full(n, -0.4 if box else -jnp.inf), ub=jnp.full(n, jnp.inf),
    )


def kkt_residuals(qp, sol):
    """Stationarity, equality, bound violation and complementarity, relative."""
    P, q, A, b, C, l, u, lb, ub = (np.asarray(a) for a in qp)
    x, y, z, zb = (np.asarray(a) for a in sol)
    stat = np.abs(P @ x + q + A.T @ y + C.T @ z + zb).max() / (1 + np.abs(q).max())
    Cx = C @ x
    prim = max(np.max(Cx - u, initial=0), np.max(l - Cx, initial=0), np.max(lb - x, initial=0),
               np.max(x - ub, initial=0), np.abs(A @ x - b).max(initial=0))
    wrong_sign = max(np.max(z[np.isinf(u)], initial=0), np.max(-z[np.isinf(l)], initial=0))
    slack = np.where(z > 0, u - Cx, np.where(z < 0, Cx - l, 0.0))
    comp = np.max(np.abs(z * np.where(np.isfinite(slack), slack, 0.0)), initial=0.0)
    return stat, prim, wrong_sign, comp


@pytest.mark.parametrize("seed", range(4))
def test_random_qps_match_clarabel_and_satisfy_kkt(seed):
    qp = random_qp(seed, box=seed % 2 == 0, n_eq=seed % 3)
    ref, st_ref, _ = jaxilc.qp.solve_qp(qp, CLARABEL)
    sol, status, iters = jaxilc.qp.solve_qp(qp, "active_set")
    assert int(st_ref) == int(status) == jaxilc.Status.SOLVED and int(iters) > 0
    np.testing.assert_allclose(sol.x, ref.x, rtol=1e-7, atol=1e-7 * float(jnp.abs(ref.x).max()))
    stat, prim, wrong_sign, comp = kkt_residuals(qp, sol)
    assert stat < 1e-10 and prim < 1e-10 and wrong_sign == 0 and comp < 1e-9


@pytest.mark.parametrize("rank", [0, 12])
def test_semidefinite_qps_by_proximal_iterations(rank):
    """A singular P (rank 12 of 30, or an LP): the proximal iterations end at a KKT point
    (which proves optimality for a convex QP; ProxSuite's objective where it solves it);
    an unbounded one (nothing stops the linear term) is reported, not answered."""
    qp = random_qp(11, n_eq=1, box=True)
    M = np.random.default_rng(12).standard_normal((30, rank))
    qp = qp._replace(P=jnp.asarray(M @ M.T), ub=jnp.full(30, 0.4))
    sol, status, _ = jaxilc.qp.solve_qp(qp, "active_set")
    assert int(status) == jaxilc.Status.SOLVED
    stat, prim, wrong_sign, comp = kkt_residuals(qp, sol)
    assert stat < 1e-10 and prim < 1e-10 and wrong_sign == 0 and comp < 1e-10
    if rank:  # (ProxSuite and Clarabel both fail on the LP)
        ref, st_ref, _ = jaxilc.qp.solve_qp(qp, jaxilc.QPSolver("proxsuite", eps_abs=1e-10))
        assert int(st_ref) == 0
        np.testing.assert_allclose(0.5 * sol.x @ qp.P @ sol.x + qp.q @ sol.x,
                                   0.5 * ref.x @ qp.P @ ref.x + qp.q @ ref.x, rtol=1e-9)
    free = qp._replace(C=qp.C[:0], l=qp.l[:0], u=qp.u[:0], lb=jnp.full(30, -jnp.inf), ub=jnp.full(30, jnp.inf))
    _, status, _ = jaxilc.qp.solve_qp(free, "active_set")
    assert int(status) != jaxilc.Status.SOLVED


def test_hot_start_changes_the_path_not_the_answer():
    qp = random_qp(7)
    cold, _, it_cold = jaxilc.qp.solve_qp(qp, "active_set")
    rng = np.random.default_rng(0)
    guesses = {
        "the answer": cold,
        "random signs": jaxilc.qp.QPSolution(*(jnp.asarray(rng.standard_normal(a.shape)) for a in cold)),
        "flipped": jax.tree_util.tree_map(lambda a: -a, cold),
    }
    for name, warm in guesses.items():
        sol, status, _iters = jaxilc.qp.solve_qp(qp, "active_set", warm)
        assert int(status) == jaxilc.Status.SOLVED, name
        np.testing.assert_allclose(sol.x, cold.x, rtol=1e-9, atol=1e-10, err_msg=name)
    _, _, it_hot = jaxilc.qp.solve_qp(qp, "active_set", cold)
    assert int(it_hot) == 0 < int(it_cold)


def test_a_large_active_set_and_too_few_slots():
    """98 active rows: solved with the default slots, reported (never cut short) with 64."""
    qp = random_qp(1, n=100, m=300, n_eq=0, box=False, scale=100.0)
    qp = qp._replace(l=jnp.full(300, -0.1), u=jnp.full(300, 0.1))
    ref, _, _ = jaxilc.qp.solve_qp(qp, CLARABEL)
    sol, status, _ = jaxilc.qp.solve_qp(qp, "active_set")
    assert np.sum(np.abs(np.asarray(sol.z)) > 0) > 64
    assert int(status) == jaxilc.Status.SOLVED
    np.testing.assert_allclose(sol.x, ref.x, rtol=1e-7, atol=1e-7 * float(jnp.abs(ref.x).max()))
    _, status, _ = jaxilc.qp.solve_qp(qp, jaxilc.QPSolver("active_set", max_active=64))
    assert int(status) == jaxilc.Status.SOLVER_ERROR
    # started from the answer's multipliers (the set-up solves for the rows a chunk at a
    # time), alone and in a batch beside a cold start: no iteration, the same answer
    hot, status, iters = jaxilc.qp.solve_qp(qp, "active_set", sol)
    assert int(status) == jaxilc.Status.SOLVED and int(iters) == 0
    np.testing.assert_allclose(hot.x, sol.x, rtol=1e-9, atol=1e-12)
    warm = jax.tree_util.tree_map(lambda a: jnp.stack([a, jnp.zeros_like(a)]), sol)
    batch, status, iters = jax.vmap(lambda w: jaxilc.qp.solve_qp(qp, "active_set", w))(warm)
    assert np.all(np.asarray(status) == jaxilc.Status.SOLVED) and int(iters[0]) == 0 < int(iters[1])
    np.testing.assert_allclose(batch.x, np.stack([sol.x, sol.x]), rtol=1e-9, atol=1e-12)


def test_failures_are_reported():
    qp = random_qp(2, n_eq=0, box=False)
    infeasible = qp._replace(l=qp.l.at[0].set(2.0), u=qp.u.at[0].set(1.0))
    indefinite = qp._replace(P=qp.P - 1e3 * jnp.eye(qp.q.shape[0]))
    cases = {
        "infeasible": (infeasible, AS, jaxilc.Status.PRIMAL_INFEASIBLE),
        "indefinite": (indefinite, AS, jaxilc.Status.SOLVER_ERROR),
        "iteration limit": (qp, jaxilc.QPSolver("active_set", max_iter=1), jaxilc.Status.MAX_ITER),
    }
    for name, (q, solver, expected) in cases.items():
        _, status, _ = jaxilc.qp.solve_qp(q, solver)
        assert int(status) == expected, name


def test_vmap_equals_a_loop_and_a_failure_stays_in_its_member():
    qps = [random_qp(s, n_eq=0) for s in (3, 4, 5)]
    qps[1] = qps[1]._replace(l=qps[1].l.at[0].set(5.0), u=qps[1].u.at[0].set(4.0))  # infeasible
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *qps)
    batch, status, iters = jax.jit(jax.vmap(lambda q: jaxilc.qp.solve_qp(q, "active_set")))(stacked)
    assert list(np.asarray(status)) == [0, jaxilc.Status.PRIMAL_INFEASIBLE, 0]
    for i in (0, 2):
        single, _, it = jaxilc.qp.solve_qp(qps[i], "active_set")
        np.testing.assert_allclose(batch.x[i], single.x, rtol=1e-12, atol=1e-14)
        assert int(iters[i]) == int(it)
    # a member that is not active costs no iteration
    _, _, it = jax.vmap(lambda q, a: jaxilc.qp.solve_qp(q, "active_set", active=a))(
        stacked, jnp.array([True, False, True]))
    assert int(it[1]) == 0 and int(it[0]) > 0


def test_host_backend_failure_isolated_to_its_member(monkeypatch):
    qps = [random_qp(s, n_eq=0, box=False) for s in (3, 4, 5)]
    bad_q = float(qps[1].q[0])
    original = _proxsuite.solve

    def flaky(problems, warms, cfg):
        if any(float(p.q[0]) == bad_q for p in problems):
            if len(problems) > 1:
                raise RuntimeError("injected failure in a batch")
            raise RuntimeError("injected failure")
        return original(problems, warms, cfg)

    monkeypatch.setattr(_proxsuite, "solve", flaky)
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *qps)
    solver = jaxilc.QPSolver("proxsuite", eps_abs=1e-10, scaling=False)  # the bad member is known by its raw q
    sol, status, _ = jax.vmap(lambda q: jaxilc.qp.solve_qp(q, solver))(stacked)
    assert list(np.asarray(status)) == [0, jaxilc.Status.SOLVER_ERROR, 0]
    assert np.all(np.isfinite(np.asarray(sol.x[0]))) and np.all(np.isfinite(np.asarray(sol.x[2])))


def test_every_status_has_a_message():
    for status in [*jaxilc.qp.QPStatus, *jaxilc.Status]:
        assert isinstance(status.message, str) and len(status.message) > 10
    for qp_status in jaxilc.qp.QPStatus:  # a step's codes are its QP's, the loop's added on top
        assert jaxilc.Status[qp_status.name] == qp_status
        assert jaxilc.Status[qp_status.name].message.startswith(qp_status.message)
    assert jaxilc.Status.SOLVER_ERROR.message.endswith("step rejected, the input is repeated")
    codes = np.array([[0, 6, 4], [5, 0, 1]])
    np.testing.assert_array_equal(jaxilc.Status.rejected(codes), [[False, False, True], [True, False, True]])
    np.testing.assert_array_equal(jax.jit(jaxilc.Status.rejected)(codes), jaxilc.Status.rejected(codes))


def test_bands_are_the_difference_rows(linear_system):
    problem, plant, _G, _ = linear_system
    u = problem.target
    F = jaxilc.model_jacobian(plant, u)
    R, _ = problem.cost_hessian(2)
    qp = build_condensed(problem, u, u, u, F, R)
    bands = Bands((1, 2, 3), 2, problem.dt)
    n = qp.q.shape[0]
    x = jnp.asarray(np.random.default_rng(0).standard_normal(n))
    k = bands.n_rows(n)
    np.testing.assert_allclose(bands.apply(x), qp.C[:k] @ x, rtol=1e-12, atol=1e-12 * float(jnp.abs(qp.C[:k] @ x).max()))
    np.testing.assert_allclose(setup(qp, bands).norms[:k], np.linalg.norm(qp.C[:k], axis=1), rtol=1e-12)
    # with and without the declared structure: the same answer
    with_bands, _, _ = jaxilc.qp.solve_qp(qp, "active_set", bands=bands)
    plain, _, _ = jaxilc.qp.solve_qp(qp, "active_set")
    np.testing.assert_allclose(with_bands.x, plain.x, rtol=1e-10, atol=1e-14)


def test_kept_setup_equals_rebuilding_and_the_reference(linear_system, monkeypatch):
    """A constant Jacobian kept for the run (with and without the Gram matrix, which large
    problems skip) gives the steps of a Jacobian recomputed each QP, and the rms curve of
    the ProxSuite path within 0.1 %."""
    from jaxilc._solver import _rows

    problem, plant, G, _ = linear_system
    u0 = problem.target
    F = jnp.asarray(G)
    runs = {}
    for name, kw in {
        "kept": {"jacobian": F, "solver": AS},
        "recomputed": {"jacobian": "fwd", "solver": AS},
        "proxsuite": {"jacobian": "fwd", "solver": jaxilc.QPSolver("proxsuite", eps_abs=1e-12)},
    }.items():
        policy = jaxilc.SQPILC(problem, plant, step_size=jaxilc.power_decay(0.8, 0.5), **kw)
        runs[name] = jaxilc.run(policy, plant, u0, 6, key=jax.random.key(1), noise_std=1e-6)
        assert np.all(np.asarray(runs[name].status) == 0), name
    monkeypatch.setattr(_rows, "GRAM_MAX", 0)
    policy = jaxilc.SQPILC(problem, plant, step_size=jaxilc.power_decay(0.8, 0.5), jacobian=F, solver=AS)
    assert policy.init(u0, plant(u0)).solver.setup.gram is None
    no_gram = jaxilc.run(policy, plant, u0, 6, key=jax.random.key(1), noise_std=1e-6)
    np.testing.assert_allclose(runs["kept"].u, runs["recomputed"].u, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(no_gram.u, runs["recomputed"].u, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(runs["kept"].rms, runs["proxsuite"].rms, rtol=1e-3)
    assert float(jnp.abs(runs["kept"].u[-1] - u0).max()) > 1e-4  # the runs did move


def test_converged_members_of_a_batch_spend_no_qp_iterations(linear_system):
    problem, plant, G, _ = linear_system
    policy = jaxilc.SQPILC(problem, plant, step_size=1.0, jacobian=jnp.asarray(G), tol=1e-9)
    keys = jax.random.split(jax.random.key(0), 2)
    res = jax.vmap(lambda k, s: jaxilc.run(policy, plant, problem.target, 5, key=k, noise_std=s))(
        keys, jnp.array([0.0, 1e-5]))
    status, iters = np.asarray(res.status), np.asarray(res.qp_iterations)
    frozen = status == jaxilc.Status.CONVERGED
    assert frozen[0].any() and not frozen[1].any()
    assert np.all(iters[frozen] == 0)


@pytest.mark.parametrize("step_scale", [False, True])
def test_rows_as_basis_atoms_and_the_gram_matrix(step_scale):
    """Every row of [A; C; I] (equalities, banded v/a/j rows, dense rows, box; with a step
    scale t: the trust rows e_b + c e_t and the vertex rows g_j ± c e_t) rebuilt from its
    atoms of the basis [I; A; C_dense] equals the row itself, products with the rows equal
    [A; C; I] x, the kept Gram matrix is B H Bᵀ, and solves with and without the structure
    agree."""
    from jaxilc._problem import difference_matrix
    from jaxilc._solver._rows import Rows, solve_rows

    N, m_u, dt = 12, 2, 0.1
    n_u = N * m_u
    n = n_u + step_scale
    rng = np.random.default_rng(0)
    G = np.concatenate([np.kron(difference_matrix(N, k, dt), np.eye(m_u)) for k in (1, 2, 3)])
    D = rng.standard_normal((5, n_u))
    if step_scale:
        c = rng.uniform(0.5, 2.0, size=(2 * n_u + 10, 1)) * np.repeat([-1.0, 1.0, 1.0, -1.0], [n_u, n_u, 5, 5])[:, None]
        shared = np.concatenate([np.eye(n_u), np.eye(n_u), D, D])
        C = np.block([[G, np.zeros((G.shape[0], 1))], [shared, c]])
        basis = np.concatenate([np.eye(n), rng.standard_normal((2, n)), np.pad(D, ((0, 0), (0, 1)))])
    else:
        C = np.concatenate([G, D])
        basis = np.concatenate([np.eye(n), rng.standard_normal((2, n)), D])
    A = basis[n : n + 2]
    M = rng.standard_normal((n, n))
    m = C.shape[0]
    bound = np.where(np.arange(m) < G.shape[0], 0.5, 0.05)  # rows after the banded ones bind too
    qp = jaxilc.qp.QP(P=jnp.asarray(M @ M.T + np.eye(n)), q=jnp.asarray(10 * rng.standard_normal(n)),
                   A=jnp.asarray(A), b=jnp.asarray(A @ (0.01 * rng.standard_normal(n))),  # 0.01 x feasible
                   C=jnp.asarray(C), l=-jnp.asarray(bound), u=jnp.asarray(bound),
                   lb=-jnp.full(n, 0.3), ub=jnp.full(n, 0.3))
    bands = Bands((1, 2, 3), m_u, dt, step_scale=step_scale)
    kept = setup(qp, bands, gram=True)
    rows = Rows(qp.A, qp.C, kept.dense, bands)
    idx = jnp.arange(2 + m + n)
    every = np.concatenate([A, C, np.eye(n)])
    np.testing.assert_allclose(rows.gather(idx), every, rtol=0, atol=1e-15)
    cols, coefs = rows.atoms(idx)
    rebuilt = np.einsum("ku,kun->kn", np.asarray(coefs), basis[np.asarray(cols)])
    np.testing.assert_array_equal(rebuilt, np.asarray(rows.gather(idx)))
    x = rng.standard_normal(n)
    np.testing.assert_allclose(rows.matvec(jnp.asarray(x)), every @ x, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(kept.norms, np.linalg.norm(every, axis=1), rtol=1e-14)
    np.testing.assert_allclose(kept.gram, basis @ np.asarray(kept.H) @ basis.T, rtol=1e-12, atol=1e-12)
    plain, status, _ = jaxilc.qp.solve_qp(qp, "active_set", bands=bands)
    dense, _, _ = jaxilc.qp.solve_qp(qp, "active_set")
    reference, _, _ = jaxilc.qp.solve_qp(qp, "proxsuite")
    assert int(status) == 0
    np.testing.assert_allclose(plain.x, dense.x, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(plain.x, reference.x, rtol=0, atol=1e-8)
    warm = plain._replace(x=jnp.zeros(n))
    for state in (None, kept_state(kept)):  # hot started, so the kept Gram matrix builds Y and S
        sol, status, _ = jaxilc.qp.solve_qp(qp, "active_set", warm, state=state, bands=bands)
        assert int(status) == 0
        np.testing.assert_allclose(sol.x, plain.x, rtol=1e-10, atol=1e-13)
    assert np.sum(np.abs(np.asarray(plain.z)[G.shape[0]:]) > 0) >= 3  # rows after the banded ones active
    # a kept H without the Gram matrix (a basis too large for it): H times rows gathered
    # from H's rows where a row is made of units, multiplied where it has a dense part
    no_gram = kept._replace(gram=None)
    scale = jnp.asarray(rng.uniform(0.5, 2.0, size=idx.shape[0]))
    scaled = scale[:, None] * rows.gather(idx)
    H = np.asarray(kept.H)
    np.testing.assert_allclose(solve_rows(no_gram, rows, idx, scale, scaled), H @ np.asarray(scaled).T,
                               rtol=1e-12, atol=1e-12)
    dense_part = np.array([not np.allclose(r[np.abs(r) > 0], np.round(r[np.abs(r) > 0])) or np.sum(r != 0) > 4
                           for r in every[:, :n_u]])  # (the band rows' coefficients: ±1, ±2, ±3, over dt^k)
    expected = np.concatenate([np.ones(2, bool), np.arange(m) >= G.shape[0] + 2 * n_u * step_scale,
                               np.zeros(n, bool)])
    np.testing.assert_array_equal(rows.dense_mask(), expected)
    assert np.all(dense_part[expected]) and np.sum(dense_part) == np.sum(expected)
    for i in (0, 3, G.shape[0] + 1, 2 + m - 1, 2 + m + 4):  # equality, banded, trust or dense, dense, box
        one = solve_rows(no_gram, rows, idx[i : i + 1], scale[i : i + 1], scaled[i : i + 1])
        np.testing.assert_allclose(one[:, 0], H @ np.asarray(scaled[i]), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rows.matvec(jnp.asarray(x), dense_rows=False), np.where(expected, 0.0, every @ x),
                               rtol=1e-13, atol=1e-13)
    sol, status, _ = jaxilc.qp.solve_qp(qp, "active_set", warm, state=kept_state(no_gram), bands=bands)
    assert int(status) == 0
    np.testing.assert_allclose(sol.x, plain.x, rtol=1e-10, atol=1e-13)


def test_schur_factor_updates_equal_a_fresh_factorisation():
    """Bordering (a slot joins) and the rank-one update after a slot leaves give the
    Cholesky factor of the new masked S, as a fresh factorisation does."""
    from jaxilc._solver._slot_factor import drop_slot, factor

    rng = np.random.default_rng(3)
    k, r = 9, 6  # slots, of which the first r are used
    M = rng.standard_normal((k, k + 2))
    S = jnp.asarray(M @ M.T)
    used = jnp.arange(k) < r
    L = factor(S, used)
    for j in (0, 2, r - 1):
        idx = jnp.where(used, jnp.arange(k), -1)
        L2, (idx2, d2) = drop_slot(L, j, [(idx, -1), (jnp.where(used, jnp.diagonal(S), 0.0), 0.0)])
        kept = [i for i in range(r) if i != j]
        assert list(np.asarray(idx2)) == kept + [-1] * (k - r + 1)
        S2 = np.zeros((k, k))
        S2[: r - 1, : r - 1] = np.asarray(S)[np.ix_(kept, kept)]
        np.testing.assert_allclose(L2, factor(jnp.asarray(S2), idx2 >= 0), rtol=0, atol=1e-12)
        np.testing.assert_allclose(d2, np.diagonal(S2), rtol=0, atol=0)
    # bordering slot r: w = L^-1 c, pivot S_rr - |w|^2
    w = np.linalg.solve(np.asarray(L), np.where(used, S[:, r], 0.0))
    L_add = np.asarray(L).copy()
    L_add[r] = np.where(np.arange(k) < r, w, 0.0)
    L_add[r, r] = np.sqrt(S[r, r] - w[:r] @ w[:r])
    np.testing.assert_allclose(L_add, factor(S, jnp.arange(k) <= r), rtol=0, atol=1e-12)


def test_batched_schur_solves_equal_one_at_a_time():
    """Under vmap the Schur solves run as substitution over the batch; each member (own
    number of used slots, leading) gets what LAPACK gives it alone."""
    from jaxilc._solver._slot_factor import factor, forward_back

    rng = np.random.default_rng(4)
    k, counts = 8, [0, 3, 8, 5]
    Ls, useds, cols = [], [], []
    for r in counts:
        M = rng.standard_normal((k, k + 1))
        used = jnp.arange(k) < r
        Ls.append(factor(jnp.asarray(M @ M.T), used))
        useds.append(used)
        cols.append(jnp.asarray(rng.standard_normal(k)))
    L, used, col = jnp.stack(Ls), jnp.stack(useds), jnp.stack(cols)
    w, r = jax.jit(jax.vmap(forward_back))(L, used, col)
    for i in range(len(counts)):
        w_i, r_i = forward_back(L[i], used[i], col[i])
        np.testing.assert_allclose(w[i], w_i, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(r[i], r_i, rtol=1e-12, atol=1e-12)
        S = np.asarray(L[i] @ L[i].T)[: counts[i], : counts[i]]
        np.testing.assert_allclose(S @ np.asarray(r[i])[: counts[i]], col[i][: counts[i]], rtol=1e-10, atol=1e-10)
    w_shared, _ = jax.vmap(forward_back, in_axes=(None, None, 0))(L[2], used[2], col)  # L shared
    np.testing.assert_allclose(w_shared[1], forward_back(L[2], used[2], col[1])[0], rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("gram", [True, False])
def test_a_chain_of_qps_from_the_last_working_set(gram):
    """QPs with one P and one set of rows, each started from the previous one's working set
    (as the policy does for a linear model): every solution matches Clarabel, the hot starts
    take fewer iterations than cold ones, and the factor carried through 25 QPs still equals
    a fresh factorisation of its S."""
    from jaxilc._solver import empty_working_set, slots
    from jaxilc._solver._rows import Rows
    from jaxilc._solver._slot_factor import factor

    base = random_qp(5, n=24, m=40, n_eq=1)
    kept = setup(base, gram=gram)
    rng = np.random.default_rng(1)
    ws = empty_working_set(slots(24, 1 + 40 + 24, None))
    solve = from_working_set(kept)
    hot, cold = [], []
    for i in range(25):
        qp = base._replace(q=base.q + 2.0 * jnp.asarray(rng.standard_normal(24)),
                           u=base.u + 0.1 * i / 25)
        sol, status, iters, ws = solve(qp, ws)
        _, _, it_cold = jaxilc.qp.solve_qp(qp, AS, state=kept_state(kept))
        assert int(status) == 0
        hot.append(int(iters))
        cold.append(int(it_cold))
        if i % 6 == 0:
            ref, _, _ = jaxilc.qp.solve_qp(qp, CLARABEL)
            np.testing.assert_allclose(sol.x, ref.x, rtol=1e-7, atol=1e-7 * float(jnp.abs(ref.x).max()))
        stat, prim, wrong_sign, comp = kkt_residuals(qp, sol)
        assert stat < 1e-10 and prim < 1e-10 and wrong_sign == 0 and comp < 1e-9
    assert sum(hot[1:]) < sum(cold[1:])
    used = ws.idx >= 0
    assert int(used.sum()) >= 3
    rows = Rows(base.A, base.C, kept.dense, None)  # S of the final set, afresh from the rows
    NA = rows.normals(ws.idx, ws.side, kept.norms)
    S = NA @ jnp.linalg.solve(base.P, NA.T)
    np.testing.assert_allclose(ws.L, factor(S, used), rtol=0, atol=1e-10 * float(jnp.abs(S).max()))
    np.testing.assert_allclose(ws.s_diag, jnp.where(used, jnp.diagonal(S), 0.0), rtol=1e-10, atol=0)
    assert (ws.Y is None) == gram


@pytest.mark.parametrize("gram", [True, False])
def test_a_hot_start_whose_rows_mostly_leave(gram):
    """A start of which about half the rows have negative multipliers in the new QP (its
    linear term turned by 0.8 rad towards another: the input swings across the limits),
    where they leave at once and the rest, refactored, start the solve (fewer iterations
    than a cold start): the answer matches Clarabel and
    the KKT conditions, the final factor equals a fresh factorisation of its S, and a
    vmapped batch (one member from the same QP, one from the new one) equals the members
    solved one at a time."""
    from jaxilc._solver import empty_working_set, slots
    from jaxilc._solver._rows import Rows
    from jaxilc._solver._slot_factor import factor

    base = random_qp(7, n=24, m=60, n_eq=0, scale=30.0)
    kept = setup(base, gram=gram)
    solve = from_working_set(kept)
    _, _, _, ws = solve(base, empty_working_set(slots(24, 60 + 24, None)))
    start = {(int(r), int(s)) for r, s in zip(ws.idx, ws.side) if r >= 0}
    flipped = base._replace(q=np.cos(0.8) * base.q + np.sin(0.8) * random_qp(8, n=24, m=60, scale=30.0).q)
    sol, status, iters, ws_new = solve(flipped, ws)
    _, _, cold, _ = solve(flipped, empty_working_set(slots(24, 60 + 24, None)))
    assert int(status) == 0 and int(iters) < int(cold)  # the survivors were a start
    final = {(int(r), int(s)) for r, s in zip(ws_new.idx, ws_new.side) if r >= 0}
    assert len(start) >= 8 and 0 < len(start & final) <= 0.6 * len(start)  # some stay, many leave
    ref, _, _ = jaxilc.qp.solve_qp(flipped, CLARABEL)
    np.testing.assert_allclose(sol.x, ref.x, rtol=1e-7, atol=1e-7 * float(jnp.abs(ref.x).max()))
    stat, prim, wrong_sign, comp = kkt_residuals(flipped, sol)
    assert stat < 1e-10 and prim < 1e-10 and wrong_sign == 0 and comp < 1e-9
    used = ws_new.idx >= 0
    NA = Rows(base.A, base.C, kept.dense, None).normals(ws_new.idx, ws_new.side, kept.norms)
    S = NA @ jnp.linalg.solve(base.P, NA.T)
    np.testing.assert_allclose(ws_new.L, factor(S, used), rtol=0, atol=1e-10 * float(jnp.abs(S).max()))

    pair = jax.tree.map(lambda a, b: jnp.stack([a, b]), base, flipped)
    batch = jax.jit(jax.vmap(lambda qp: solve_qp_from(qp, AS, state=kept_state(kept, ws))))(pair)
    for i, qp in enumerate((base, flipped)):
        one = solve(qp, ws)
        np.testing.assert_allclose(batch[0].x[i], one[0].x, rtol=1e-9, atol=1e-12 * float(jnp.abs(one[0].x).max()))
        assert int(batch[1][i]) == int(one[1]) == 0
