"""Factorisations that run member by member under vmap (jaxilc._linalg)."""

import re

import jax
import jax.numpy as jnp
import numpy as np

import jaxilc
from jaxilc import _linalg


def spd_batch(count=3, n=5, seed=0):
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((count, n, n))
    return jnp.asarray(M @ np.swapaxes(M, 1, 2) + 0.5 * np.eye(n)), jnp.asarray(rng.standard_normal((count, n)))


def lapack_operands(lowered_text):
    """Shapes of the first operand of every LAPACK custom call in a lowered module."""
    calls = re.findall(r"custom_call @(lapack_\w+)\((.*?)\).*?:\s*\((tensor<[^>]*>)", lowered_text)
    return [(name, tuple(int(d) for d in re.findall(r"(\d+)x", shape))) for name, _, shape in calls]


def test_vmap_equals_a_loop():
    A, b = spd_batch()
    L = jax.vmap(_linalg.cholesky)(A)
    x = jax.vmap(_linalg.cho_solve)(L, b)
    y = jax.vmap(_linalg.solve)(A, b)
    w, V = jax.vmap(_linalg.eigh)(A)
    for i in range(A.shape[0]):
        np.testing.assert_allclose(L[i], np.linalg.cholesky(A[i]), rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(x[i], np.linalg.solve(A[i], b[i]), rtol=1e-10)
        np.testing.assert_allclose(y[i], np.linalg.solve(A[i], b[i]), rtol=1e-10)
        np.testing.assert_allclose(w[i], np.linalg.eigvalsh(A[i]), rtol=1e-12)
        np.testing.assert_allclose(V[i] @ jnp.diag(w[i]) @ V[i].T, A[i], rtol=1e-10, atol=1e-12)
    # one argument shared by the batch, nested vmaps
    shared = jax.vmap(_linalg.cho_solve, in_axes=(None, 0))(L[0], b)
    np.testing.assert_allclose(shared[2], np.linalg.solve(A[0], b[2]), rtol=1e-10)
    nested = jax.vmap(jax.vmap(_linalg.cholesky))(jnp.stack([A, A]))
    np.testing.assert_allclose(nested[1], L, rtol=1e-14)


def test_where_needed_runs_f_only_for_the_members_that_need_it():
    calls = []

    def f(state, scale):
        jax.debug.callback(lambda: calls.append(1))
        return state * scale

    pred = jnp.array([True, False, True])
    state = jnp.arange(3.0) + 1.0
    for one_by_one in (False, True):
        g = _linalg.where_needed(f, one_by_one=one_by_one)
        np.testing.assert_array_equal(jax.vmap(g, in_axes=(0, 0, None))(pred, state, 10.0), [10.0, 2.0, 30.0])
        np.testing.assert_array_equal(jax.vmap(g)(pred, state, jnp.array([2.0, 3.0, 4.0])), [2.0, 2.0, 12.0])
        nested = jax.vmap(jax.vmap(g, in_axes=(0, 0, None)), in_axes=(0, 0, None))(
            jnp.stack([pred, ~pred]), jnp.stack([state, state]), 10.0)
        np.testing.assert_array_equal(nested, [[10.0, 2.0, 30.0], [1.0, 20.0, 3.0]])
        calls.clear()
        jax.block_until_ready(jax.vmap(g, in_axes=(0, 0, None))(jnp.zeros(3, bool), state, 10.0))
        assert not calls  # no member needs it: f does not run
        assert float(g(True, 2.0, 3.0)) == 6.0 and float(g(False, 2.0, 3.0)) == 2.0


def test_eigh_derivatives_match_finite_differences():
    A, _ = spd_batch(count=1, n=4, seed=3)
    A = A[0]
    D = jnp.asarray(np.random.default_rng(4).standard_normal((4, 4)))
    D = D + D.T

    def f(M):  # what psd_clip does, of a shifted matrix so that some eigenvalues are cut
        w, V = _linalg.eigh(M - 2.0 * jnp.eye(4))
        return jnp.sum(jnp.sin((V * jnp.maximum(w, 0.0)[None, :]) @ V.T))

    h = 1e-6
    fd = (f(A + h * D) - f(A - h * D)) / (2 * h)
    np.testing.assert_allclose(jnp.vdot(jax.grad(f)(A), D), fd, rtol=1e-6)
    np.testing.assert_allclose(jax.jvp(f, (A,), (D,))[1], fd, rtol=1e-6)
    batched = jax.vmap(jax.grad(f))(jnp.stack([A, A + 0.1 * D]))
    np.testing.assert_allclose(batched[0], jax.grad(f)(A), rtol=1e-12)


def test_no_batched_lapack_call_in_a_vmapped_run(nonlinear_system):
    """A batched LAPACK call can deadlock XLA's CPU pool: a vmapped run with the in-XLA
    solver (changing Jacobian), the exact Hessian and its gradient holds none."""
    problem, plant, model = nonlinear_system
    policy = jaxilc.SQPILC(problem, model, step_size=0.5, solver="active_set", hessian="exact")
    u0 = problem.target

    def final_rms(eta_scale, key):
        scaled = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(0.5 * eta_scale, 0.5),
                               solver="active_set", hessian="exact")
        return jaxilc.run(scaled, plant, u0, 2, key=key, noise_std=1e-6).rms[-1]

    keys = jax.random.split(jax.random.key(0), 3)
    texts = [
        jax.jit(jax.vmap(lambda k: jaxilc.run(policy, plant, u0, 2, key=k, noise_std=1e-6).rms)).lower(keys).as_text(),
        jax.jit(jax.vmap(jax.grad(final_rms), in_axes=(None, 0))).lower(1.0, keys).as_text(),
    ]
    for text in texts:
        calls = lapack_operands(text)
        names = {name for name, _ in calls}
        assert any("potrf" in n for n in names) and any("syevd" in n for n in names), names
        batched = [(name, shape) for name, shape in calls if len(shape) > 2]
        assert not batched, batched
