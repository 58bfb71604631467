"""The interior-point path (crash start + active-set finish) against Clarabel, and the
choice of path: no default limit of the active-set solver rejects a QP."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxilc
from jaxilc._problem import difference_matrix
from jaxilc._solver import Bands, Path, setup

CLARABEL = jaxilc.QPSolver(backend="clarabel", eps_abs=1e-11)
N, M_U, DT = 100, 2, 0.01


def banded_qp(seed, bounds=(0.02, 0.015, 0.03)):
    """n = 200 inputs, 594 difference rows (v, a, j) with tight bounds and a few dense rows:
    a QP with more active rows than the active-set solver's default 128 slots."""
    rng = np.random.default_rng(seed)
    n = N * M_U
    G = np.concatenate([np.kron(difference_matrix(N, k, DT), np.eye(M_U)) * DT**k for k in (1, 2, 3)])
    D = rng.standard_normal((4, n)) / np.sqrt(n)
    B = rng.standard_normal((n, n)) / np.sqrt(n)
    C = np.concatenate([G, D])
    bound = np.concatenate([np.full((N - k) * M_U, b) for k, b in zip((1, 2, 3), bounds)] + [np.full(4, 0.5)])
    return jaxilc.qp.QP(P=jnp.asarray(B @ B.T + 0.05 * np.eye(n)), q=jnp.asarray(rng.standard_normal(n)),
                     A=jnp.zeros((0, n)), b=jnp.zeros(0), C=jnp.asarray(C),
                     l=-jnp.asarray(bound), u=jnp.asarray(bound),
                     lb=jnp.full(n, -jnp.inf), ub=jnp.full(n, jnp.inf))


BANDS = Bands((1, 2, 3), M_U, 1.0)


@pytest.fixture(scope="module")
def heavy():
    qp = banded_qp(0)
    ref, status, _ = jaxilc.qp.solve_qp(qp, CLARABEL)
    assert int(status) == 0
    return qp, ref


def test_every_xla_backend_solves_a_qp_with_more_active_rows_than_slots(heavy):
    """More than 128 rows active: every backend inside XLA answers as Clarabel does, the
    default ones on the interior-point path; only slots the user chose reject it."""
    qp, ref = heavy
    assert np.sum(np.abs(np.asarray(ref.z)) > 1e-9 * np.abs(np.asarray(ref.z)).max()) > 128
    scale = float(jnp.abs(ref.x).max())
    for backend in ("auto", "active_set", "interior_point"):
        sol, status, _, _, path = jaxilc._solver.solve_qp_from(qp, backend, bands=BANDS)
        assert int(status) == jaxilc.Status.SOLVED, backend
        assert int(path) == Path.INTERIOR_POINT, backend
        np.testing.assert_allclose(sol.x, ref.x, rtol=0, atol=1e-8 * scale)
        stationarity = qp.P @ sol.x + qp.q + qp.C.T @ sol.z + sol.z_box
        assert float(jnp.abs(stationarity).max()) < 1e-10 * float(jnp.abs(qp.q).max())
    _, status, _ = jaxilc.qp.solve_qp(qp, jaxilc.QPSolver("active_set", max_active=64), bands=BANDS)
    assert int(status) == jaxilc.Status.SOLVER_ERROR


def test_the_crash_start_finds_the_active_set(heavy):
    """The interior-point iterations alone find the active rows: the active-set finish
    then changes almost none of them, where a cold active-set solve adds each one."""
    from jaxilc._solver import _active_set, _interior_point

    qp, ref = heavy
    kept = setup(qp, BANDS)
    z0, taken = jax.jit(lambda qp: _interior_point.crash_start(qp, kept, BANDS))(qp)
    Cx = np.asarray(qp.C @ ref.x)
    at_upper = Cx >= np.asarray(qp.u) - 1e-9
    at_lower = Cx <= np.asarray(qp.l) + 1e-9
    z = np.asarray(z0[: qp.C.shape[0]])
    assert (at_upper | at_lower).sum() > 128
    assert np.all(at_upper[z > 0]) and np.all(at_lower[z < 0])  # only rows at the bound of its sign
    finish = _active_set.solve(qp, z0, kept, jnp.ones((), bool), bands=BANDS, max_active=qp.q.shape[0])
    cold = _active_set.solve(qp, jnp.zeros_like(z0), kept, jnp.ones((), bool), bands=BANDS,
                             max_active=qp.q.shape[0])
    assert int(finish[2]) == int(cold[2]) == 0
    assert int(finish[3]) <= 0.1 * int(cold[3]), (int(finish[3]), int(cold[3]), int(taken))


def test_a_batch_takes_each_members_path(heavy):
    """vmap over a QP that needs the interior-point path and one that does not (every row
    loose): each member gets its own path and the answer it gets alone."""
    qp, _ = heavy
    loose = qp._replace(l=qp.l * 1e3, u=qp.u * 1e3)
    pair = jax.tree.map(lambda a, b: jnp.stack([a, b]), qp, loose)
    solve = lambda q: jaxilc._solver.solve_qp_from(q, "auto", bands=BANDS)
    sol, status, _, _, path = jax.jit(jax.vmap(solve))(pair)
    assert list(np.asarray(path)) == [Path.INTERIOR_POINT, Path.ACTIVE_SET]
    for i, member in enumerate((qp, loose)):
        one = solve(member)
        assert int(status[i]) == int(one[1]) == 0
        np.testing.assert_allclose(sol.x[i], one[0].x, rtol=0, atol=1e-10 * float(jnp.abs(one[0].x).max()))


def test_gradients_through_the_interior_point_path(heavy):
    """d(sum x)/dq through the interior-point path equals central differences."""
    qp, _ = heavy
    v = jnp.asarray(np.random.default_rng(5).standard_normal(qp.q.shape[0]))

    def f(t):
        sol, _, _ = jaxilc.qp.solve_qp(qp._replace(q=qp.q + t * v), "interior_point", bands=BANDS)
        return jnp.sum(sol.x)

    g = jax.grad(f)(0.0)
    h = 1e-6
    fd = (f(h) - f(-h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-5)
