"""Models with a finite causal memory (``window``): the compressed Jacobian, the block
product FᵀQF, and SQP-ILC with ``window=`` against the same runs without it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DT, circle

import jaxilc
from jaxilc import _window


def fir_model(window, n_inputs=2, n_outputs=2, seed=0):
    """``y(t) = u(t)[:m] + 0.3 tanh(Σ_{l < window} h_l u(t - l))`` with ``u(t < 0) = u(0)``:
    memory exactly ``window`` samples."""
    h = jnp.asarray(np.random.default_rng(seed).standard_normal((window, n_outputs, n_inputs)) / window)

    def model(u):
        N = u.shape[0]
        padded = jnp.concatenate([jnp.repeat(u[:1], window - 1, axis=0), u])
        lagged = jnp.stack([padded[window - 1 - lag : window - 1 - lag + N] for lag in range(window)], axis=1)
        return u[:, :n_outputs] + 0.003 * jnp.tanh(jnp.einsum("lbi,nli->nb", h, lagged) / 0.01)

    return model


@pytest.mark.parametrize("mode", ["fwd", "rev"])
@pytest.mark.parametrize("N,window", [(37, 5), (12, 12), (20, 30), (9, 1)])
def test_the_compressed_jacobian_is_jacfwd(mode, N, window):
    model = fir_model(window, n_inputs=3, n_outputs=2)
    u = jnp.asarray(0.01 * np.random.default_rng(1).standard_normal((N, 3)))
    expected = jax.jacfwd(model)(u).reshape(2 * N, 3 * N)
    got = jaxilc.model_jacobian(model, u, mode, window=window)
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-15 * float(jnp.max(jnp.abs(expected))))


@pytest.mark.parametrize("N,window,m,m_u", [(40, 7, 2, 3), (33, 5, 1, 2), (30, 1, 3, 1), (100, 2, 2, 1), (20, 12, 2, 2), (10, 3, 2, 2)])
def test_the_block_product_is_the_dense_one(N, window, m, m_u):
    rng = np.random.default_rng(N)
    F = rng.standard_normal((N, m, N, m_u)) * _window.band_mask(N, window)[:, None, :, None]
    F = jnp.asarray(F.reshape(N * m, N * m_u))
    Qa = rng.standard_normal((m, m))
    Qa = jnp.asarray(Qa @ Qa.T + np.eye(m))  # not diagonal: the axes' weights couple
    dense = F.T @ (2.0 * jnp.kron(jnp.eye(N), Qa)) @ F
    assert _window._blocks_pay(N, window) or window >= N / 2
    np.testing.assert_allclose(_window.gram(F, Qa, N, window), dense, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(dense))))


def _problem(N=48):
    return jaxilc.TrackingProblem(circle(N, radius=0.004), DT, Qa=1e6, Ra=1e-2, v_max=0.05, a_max=1.0,
                                  workspace=(-0.00805, 0.00402))


def test_a_run_with_a_window_is_the_run_without(eta0=0.5):
    """The same QPs to round-off, so the same inputs: through jacfwd's compression and the
    block product (N = 48, window 6: 8 blocks), limits and workspace binding."""
    problem, window = _problem(), 6
    model, plant = fir_model(window), fir_model(window, seed=1)
    u0 = problem.target
    runs = {}
    for w in (None, window):
        policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(eta0, 0.5), window=w)
        runs[w] = jaxilc.run(policy, plant, u0, 6)
        assert not np.any(jaxilc.Status.rejected(runs[w].status))
    scale = float(jnp.max(jnp.abs(runs[None].u)))
    np.testing.assert_allclose(runs[window].u, runs[None].u, rtol=0, atol=1e-9 * scale)
    assert float(runs[None].rms[-1]) < 0.5 * float(runs[None].rms[0])  # it learns: the test is not vacuous


def test_a_constant_banded_jacobian_with_a_window():
    problem, window = _problem(), 4
    model = fir_model(window)
    F = jaxilc.model_jacobian(model, problem.target)
    runs = [jaxilc.run(jaxilc.SQPILC(problem, model, jacobian=F, window=w), model, problem.target, 3) for w in (None, window)]
    np.testing.assert_allclose(runs[1].u, runs[0].u, rtol=0, atol=1e-9 * float(jnp.max(jnp.abs(runs[0].u))))


def test_a_wrong_window_is_refused_by_name():
    problem = _problem()
    model = fir_model(6)
    u0 = problem.target
    with pytest.raises(ValueError, match="window=3 but the model's derivative"):  # compressed Jacobian mixes columns
        jaxilc.SQPILC(problem, model, window=3).init(u0, model(u0))
    with pytest.raises(ValueError, match="window=3 but the Jacobian has entries"):  # an array: at construction
        jaxilc.SQPILC(problem, model, jacobian=jaxilc.model_jacobian(model, u0), window=3)
    with pytest.raises(ValueError, match="window must be"):
        jaxilc.SQPILC(problem, model, window=0)
    with pytest.raises(ValueError, match="window needs formulation='condensed'"):
        jaxilc.SQPILC(problem, model, window=6, formulation="full")
    with pytest.raises(ValueError, match="window=3 but the model's derivative"):  # run checks before it compiles
        jaxilc.run(jaxilc.SQPILC(problem, model, window=3), model, u0, 2)
    jaxilc.SQPILC(problem, model, window=6).init(u0, model(u0))  # the right one passes
