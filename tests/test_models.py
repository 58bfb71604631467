"""Reusable model pieces: the lifted linear fit; the stage's identification data."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxilc import stage
from jaxilc.models import LiftedLinear, fit_lifted_linear
from jaxilc.stage._data import (
    COVERAGE,
    FAMILIES,
    HELD_OUT,
    family_references,
    make_dataset,
    max_acceleration,
    splits,
)


def test_lifted_fit_recovers_a_known_causal_linear_system():
    rng = np.random.default_rng(0)
    N, lags = 30, 6
    H = rng.standard_normal((lags, 2, 2)) * np.exp(-np.arange(lags))[:, None, None]
    c = np.array([1e-3, -2e-3])

    def truth(u):  # direct convolution, rest at u(0) before the start
        padded = np.concatenate([np.repeat(u[:1], lags - 1, 0), u])
        return c + sum(padded[lags - 1 - l : lags - 1 - l + N] @ H[l].T for l in range(lags))

    u = rng.standard_normal((12, N, 2))
    y = np.stack([truth(x) for x in u])
    model = fit_lifted_linear(u, y, lags=lags)
    assert isinstance(model, LiftedLinear) and model.H.shape == (lags, 2, 2)
    u_new = rng.standard_normal((N, 2))
    np.testing.assert_allclose(model(jnp.asarray(u_new)), truth(u_new), rtol=1e-8, atol=1e-10)
    G = model.matrix(N)
    assert G.shape == (2 * N, 2 * N)
    np.testing.assert_allclose(G @ u_new.ravel() + np.tile(c, N), truth(u_new).ravel(), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(jax.jacfwd(model)(jnp.asarray(u_new)).reshape(2 * N, 2 * N), G, atol=1e-12)
    blocks = np.asarray(G).reshape(N, 2, N, 2).transpose(0, 2, 1, 3)  # (i, j, out, in)
    assert np.all(blocks[np.triu_indices(N, 1)] == 0)  # causal: block lower-triangular
    longer = rng.standard_normal((2 * N, 2))  # the model runs on trials of any length
    np.testing.assert_allclose(model(jnp.asarray(longer))[:N], truth(longer[:N]), rtol=1e-8, atol=1e-10)
    for n in (1, lags - 2, N, 2 * N):  # the call is the lifted product, to round-off
        x = rng.standard_normal((n, 2))
        exact = model.matrix(n) @ x.ravel() + np.tile(model.c, n)
        np.testing.assert_allclose(np.ravel(model(jnp.asarray(x))), exact, rtol=0, atol=1e-13 * np.abs(exact).max())
    batch = jnp.asarray(u)  # vmap equals a loop
    np.testing.assert_allclose(jax.vmap(model)(batch), np.stack([model(x) for x in batch]), rtol=0, atol=1e-15)


def test_lifted_fit_rejects_bad_data():
    with pytest.raises(ValueError, match="u"):
        fit_lifted_linear(np.zeros((3, 10)), np.zeros((3, 10, 2)))
    with pytest.raises(ValueError, match="same trials"):
        fit_lifted_linear(np.zeros((3, 10, 2)), np.zeros((2, 10, 2)))
    with pytest.raises(ValueError, match="lags"):
        fit_lifted_linear(np.zeros((3, 10, 2)), np.zeros((3, 10, 2)), lags=11)


@pytest.mark.parametrize("family", FAMILIES)
def test_reference_families_are_seeded_at_rest_and_within_limits(family):
    a = family_references(family, 1, 6)
    np.testing.assert_array_equal(a, family_references(family, 1, 6))
    assert not np.allclose(a, family_references(family, 2, 6))
    assert a.shape == (6, 314, 2)
    acc = max_acceleration(a)
    assert np.all(acc <= 3.0 + 1e-9) and np.all(acc > 0.1)
    assert np.all(np.abs(np.asarray(a)) <= 0.95 * 0.01 + 1e-12)  # inside 95 % of the workspace
    np.testing.assert_allclose(a[:, 1], a[:, 0], atol=1e-6)  # starts (nearly) at rest


@pytest.mark.parametrize("family", COVERAGE)
def test_coverage_families_start_abruptly_within_limits(family):
    a = np.asarray(family_references(family, 1, 6))
    np.testing.assert_array_equal(a, family_references(family, 1, 6))
    acc = max_acceleration(a)
    assert np.all(acc <= 3.0 + 1e-9) and np.all(acc > 0.1)
    assert np.all(np.abs(a) <= 0.95 * 0.01 + 1e-12)
    start_speed = np.linalg.norm(a[:, 1] - a[:, 0], axis=1) / stage.DT
    assert np.all(start_speed > 1e-3)  # moving from the first sample on, like the study's start
    speed = np.linalg.norm(np.diff(a, axis=1), axis=2) / stage.DT
    if family == "constant_speed":  # one arc-length speed: the chord speed is that but on sharp turns
        ratio = speed / np.median(speed, axis=1, keepdims=True)
        assert np.all(np.mean(np.abs(ratio - 1) < 0.02, axis=1) > 0.9) and np.all(ratio < 1 + 1e-5)
    else:  # most of its acceleration in the correction's 4-40 Hz band
        acc = np.diff(a, n=2, axis=1)[:, 2:]
        power = np.abs(np.fft.rfft(acc, axis=1)) ** 2
        band = np.fft.rfftfreq(acc.shape[1], stage.DT) > 4.0
        assert np.all(power[:, band].sum(axis=(1, 2)) > 0.8 * power.sum(axis=(1, 2)))


def test_training_data_leave_the_held_out_families_out():
    assert set(HELD_OUT) < set(FAMILIES)
    trained = [f for f in FAMILIES if f not in HELD_OUT]
    data = make_dataset(4, 2, 40, noise_std=0.0)
    expected = np.concatenate([np.asarray(family_references(f, 4, 2, 40)) for f in trained])
    np.testing.assert_array_equal(data.u, expected)
    with pytest.raises(ValueError, match="family must be one of"):
        family_references("spiral", 0, 1)
    doubled = make_dataset(4, 2, 40, noise_std=0.0, plant=lambda u: 2 * u)  # any plant in place of the simulator
    np.testing.assert_array_equal(doubled.u, expected)
    np.testing.assert_array_equal(doubled.y, 2 * expected)
    with pytest.raises(ValueError, match="params .* or plant, not both"):
        make_dataset(4, 2, 40, plant=lambda u: u, params=stage.StageParams())


def test_splits_are_disjoint_and_reproducible():
    one = splits(0, sizes=(3, 2, 2), n=50)
    two = splits(0, sizes=(3, 2, 2), n=50)
    np.testing.assert_array_equal(one["test"].y, two["test"].y)
    assert not np.allclose(one["train"].u[0], one["test"].u[0])


def test_windowed_mlp_sees_exactly_its_window():
    from flax import nnx

    from jaxilc.models import WindowedMLP, as_plant

    model = WindowedMLP(8, rngs=nnx.Rngs(0), hidden=(16,))
    plant = as_plant(model)
    u = jnp.asarray(np.random.default_rng(0).standard_normal((40, 2))) * 1e-3
    y = plant(u)
    assert y.shape == (40, 2)
    bumped = u.at[10].add(1e-3)
    dy = np.abs(np.asarray(plant(bumped) - y)).max(axis=1)
    assert np.all(dy[:10] == 0)  # causal
    assert np.all(dy[10:18] > 0)  # seen while inside the 8-sample window
    assert np.all(dy[18:] == 0)  # older than the window: no effect
    F = jax.jacfwd(plant)(u)
    assert bool(jnp.all(jnp.isfinite(F)))


def test_tiny_training_run_reduces_the_loss():
    from flax import nnx

    from jaxilc.models import WindowedMLP, as_plant, fit

    rng = np.random.default_rng(1)
    u = jnp.asarray(rng.standard_normal((24, 30, 2))) * 1e-3
    lag = jnp.concatenate([u[:, :1], u[:, :-1]], axis=1)
    y = 0.7 * u + 0.3 * lag + 1e-4 * jnp.tanh(u / 1e-3)  # a small nonlinear causal system
    model = WindowedMLP(4, rngs=nnx.Rngs(0), hidden=(16,), output_scale=1e-3)

    def base(x):
        return x  # a residual on top of the input

    before = float(jnp.mean((jax.vmap(as_plant(model, base))(u[16:]) - y[16:]) ** 2))
    report = fit(model, (u[:16], y[:16]), (u[16:], y[16:]), base=base, epochs=150, learning_rate=1e-2, batch_size=8)
    after = float(jnp.mean((jax.vmap(as_plant(model, base))(u[16:]) - y[16:]) ** 2))
    assert after < 0.2 * before
    np.testing.assert_allclose(after, report.validation[report.best_epoch], rtol=1e-9)


def test_windowed_jacobian_equals_jacfwd_with_and_without_a_base():
    from flax import nnx

    from jaxilc.models import WindowedMLP, as_plant, windowed_jacobian

    rng = np.random.default_rng(3)
    model = WindowedMLP(6, rngs=nnx.Rngs(1), hidden=(12, 12))
    H = jnp.asarray(rng.standard_normal((5, 2, 2)))
    base = LiftedLinear(H, jnp.array([1e-4, -1e-4]))
    u = jnp.asarray(rng.standard_normal((20, 2))) * 2e-3
    for b in (None, base):
        plant = as_plant(model, b)
        expected = jax.jacfwd(plant)(u).reshape(40, 40)
        np.testing.assert_allclose(windowed_jacobian(model, b)(u), expected, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(windowed_jacobian(model, base, base.jacobian)(u), expected, rtol=1e-10, atol=1e-14)
    short = u[:4]  # shorter than the window: every lag folds onto u(0)
    np.testing.assert_allclose(windowed_jacobian(model)(short), jax.jacfwd(as_plant(model))(short).reshape(8, 8),
                               rtol=1e-10, atol=1e-14)
