"""The Policy contract, checked once for every policy in POLICIES: ``policy.step`` one
trial at a time equals ``jaxilc.run``; a failed (NaN) measurement keeps the whole state and
says so; a policy and its state are pytrees that flatten and rebuild; the state survives
save_state/load_state bit for bit and steps as the one in memory. A new policy is checked
by adding one entry."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DT, circle, same_bits

import jaxilc
from jaxilc.demo import servo_plant

TARGET = circle(radius=0.002)
PLANT = servo_plant(DT, omega_n=2 * np.pi * 8.0, friction=0.3, v_s=0.01)
MODEL = servo_plant(DT, omega_n=2 * np.pi * 8.0, friction=0.2, v_s=0.01, coupling=0.0)


def _problem(**kw):
    return jaxilc.TrackingProblem(TARGET, DT, Qa=1e6, Ra=1e-2, a_max=1.0, j_max=40.0, **kw)


def _robust():
    problem = _problem(workspace=(np.asarray(TARGET).min(axis=0) - 1e-3, np.asarray(TARGET).max(axis=0) + 1e-3))
    F = jaxilc.model_jacobian(MODEL, TARGET)
    unc = jaxilc.Uncertainty(F, remainder=1e-5, noise=1e-6, trust_region=2e-4)
    return jaxilc.SQPILC(problem, MODEL, step_size=jaxilc.power_decay(0.8, 0.5), jacobian=F, uncertainty=unc)


POLICIES = {
    "sqp": lambda: jaxilc.SQPILC(_problem(), MODEL),
    "sqp_kept": lambda: jaxilc.SQPILC(_problem(), MODEL, jacobian=jaxilc.model_jacobian(MODEL, TARGET)),
    "sqp_robust": _robust,
    "gradient": lambda: jaxilc.GradientILC(_problem(), MODEL, gain=3e-7),
    "norm_optimal": lambda: jaxilc.NormOptimalILC(_problem(), MODEL, input_change_weight=1e-3),
    "heuristic": lambda: jaxilc.HeuristicILC(_problem(), kp=0.3, kd=0.001, lead=1, q_cutoff=20.0),
    "model_free": lambda: jaxilc.ModelFreeILC(_problem(), gain=3e-7, probe=1e-4),
}


def _measure(u, trial):
    noise = 1e-6 * np.random.default_rng(trial).standard_normal(TARGET.shape)
    return np.asarray(PLANT(jnp.asarray(u))) + noise


def _learned(policy, trials=3):
    u0 = policy.first_input(TARGET)
    state = policy.init(u0, _measure(u0, 0))
    for k in range(trials):
        state, _ = policy.step(state, _measure(policy.input(state), k + 1))
    return state


@pytest.fixture(params=list(POLICIES), scope="module")
def policy(request):
    return POLICIES[request.param]()


def test_step_by_step_equals_run(policy):
    res = jaxilc.run(policy, PLANT, TARGET, 4)
    u = res.u[0]
    state = policy.init(u, PLANT(u))
    for k in range(4):
        state, info = policy.step(state, PLANT(policy.input(state)))
        assert int(info.status) == int(res.status[k])
        np.testing.assert_allclose(policy.input(state), res.u[k + 1], rtol=1e-10, atol=1e-15)
    assert not np.any(jaxilc.Status.rejected(res.status))
    # a law solves no QP and says so; SQP-ILC names the path that solved each QP
    assert np.all(res.qp_path == jaxilc.Path.NONE) != isinstance(policy, jaxilc.SQPILC)
    assert res.rms[-1] < res.rms[0]


def test_a_failed_measurement_keeps_the_state_and_says_so(policy):
    state = _learned(policy)
    kept, info = policy.step(state, jnp.full(TARGET.shape, jnp.nan))
    assert int(info.status) == jaxilc.Status.BAD_MEASUREMENT
    assert same_bits(kept, state)
    np.testing.assert_array_equal(policy.input(kept), policy.input(state))
    assert np.all(np.asarray(info.du) == 0.0)


def test_policy_and_state_are_pytrees(policy):
    state = _learned(policy, 1)
    leaves, structure = jax.tree.flatten(state)
    assert same_bits(jax.tree.unflatten(structure, leaves), state)
    arrays, rest = eqx.partition(policy, eqx.is_array)
    rebuilt = eqx.combine(jax.tree.map(jnp.copy, arrays), rest)
    assert jax.tree.structure(rebuilt) == jax.tree.structure(policy)
    assert same_bits(eqx.filter(rebuilt, eqx.is_array), arrays)
    y = _measure(policy.input(state), 7)
    assert same_bits(rebuilt.step(state, y), policy.step(state, y))


def test_the_state_round_trips_through_a_file_bit_for_bit(policy, tmp_path):
    state = _learned(policy)
    jaxilc.save_state(tmp_path / "s.npz", policy, state, {"trial": 3, "note": "x"})
    saved = jaxilc.load_state(tmp_path / "s.npz", policy)
    assert saved.metadata == {"trial": 3, "note": "x"}
    assert same_bits(saved.state, state)
    assert jax.tree.structure(saved.state) == jax.tree.structure(state)
    y = _measure(policy.input(state), 9)  # the loaded state steps exactly as the one kept in memory
    assert same_bits(policy.step(saved.state, y), policy.step(state, y))


def test_what_an_update_passes_through_comes_back_uncopied():
    """``policy.step`` returns the leaves that the update passed through (SQP-ILC's kept QP
    set-up and the solver's factorisation) as the very buffers that went in: a step does not copy them."""
    policy = POLICIES["sqp_kept"]()
    state = _learned(policy, 1)
    new, _ = policy.step(state, _measure(policy.input(state), 5))
    kept = jax.tree.leaves((state.kept, state.solver.setup))
    assert kept and all(a is b for a, b in zip(jax.tree.leaves((new.kept, new.solver.setup)), kept, strict=True))
    assert new.u is not state.u
