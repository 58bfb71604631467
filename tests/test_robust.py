"""Robust output constraints (jaxilc.Uncertainty): theory on linear plants drawn from the set."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DT, N, circle, lifted_matrix

import jaxilc

G0 = lifted_matrix()
DIRECTIONS = np.stack([0.2 * G0, 0.1 * (lifted_matrix(tau=1.0) - G0)])  # gain ±20 %, a faster plant
LOWER, UPPER = np.array([-0.00208, -0.00408]), np.array([0.00208, 0.00008])  # 4 % around the circle
NU = 1e-5  # the noise bound: the noise is uniform on [-NU, NU]


def problem():
    return jaxilc.TrackingProblem(circle(radius=0.002), DT, Qa=1e6, Ra=1e-2, v_max=0.2, a_max=2.0, j_max=100.0,
                                  workspace=(LOWER, UPPER))


def policy(uncertainty=None, eta0=1.0, c=0.5, **kw):
    model = lambda u: (jnp.asarray(G0) @ u.ravel()).reshape(u.shape)
    return jaxilc.SQPILC(problem(), model, step_size=jaxilc.power_decay(eta0, c), jacobian=jnp.asarray(G0),
                         uncertainty=uncertainty, **kw)


def family(noise=NU, **kw):
    return jaxilc.Uncertainty(G0, DIRECTIONS, noise=noise, **kw)


@eqx.filter_jit
def trials(policy, deltas, key, amplitude):
    """Measured outputs ``(K+1, N, 2)`` of 12 trials on ``G0 + Σ δ_i G_i`` with noise
    uniform on ``[-amplitude, amplitude]``, and the statuses."""
    G = jnp.asarray(G0) + jnp.tensordot(deltas, jnp.asarray(DIRECTIONS), 1)
    keys = jax.random.split(key, 13)
    measure = lambda u, k: (G @ u.ravel()).reshape(u.shape) + amplitude * jax.random.uniform(
        k, u.shape, minval=-1.0, maxval=1.0)
    u0 = jnp.zeros((N, 2))
    y0 = measure(u0, keys[0])

    def trial(carry, k):
        state, y = carry
        state, info = policy.update(state, y)
        y = measure(policy.input(state), k)
        return (state, y), (y, policy.input(state), info.status)

    _, (ys, us, status) = jax.lax.scan(trial, (policy.init(u0, y0), y0), keys[1:])
    return jnp.concatenate([y0[None], ys]), jnp.concatenate([u0[None], us]), status


def outside(ys):
    """The largest excursion of each trial's measured output beyond the tube (> 0: outside)."""
    ys = np.asarray(ys)
    return np.max(np.maximum(LOWER - ys, ys - UPPER), axis=(-2, -1))


def draw(n, seed=0):
    rng = np.random.default_rng(seed)
    deltas = rng.uniform(-1.0, 1.0, (n, 2))
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])[:n]
    deltas[: len(corners)] = corners  # the corners of the set first
    return jnp.asarray(deltas), jax.random.split(jax.random.key(seed), n)


def batch(pol, amplitude=NU, n=12):
    deltas, keys = draw(n)
    return eqx.filter_vmap(trials, in_axes=(None, 0, 0, None))(pol, deltas, keys, jnp.asarray(amplitude))


def test_the_measured_output_never_leaves_the_tube_for_plants_of_the_set():
    ys, _, status = batch(policy(family()))
    assert np.all(np.asarray(status) == jaxilc.Status.SOLVED)
    assert outside(ys).max() <= 0.0


def test_the_nominal_policy_on_the_same_plants_leaves_it():
    ys, _, _ = batch(policy())
    assert (outside(ys) > 0).mean() > 0.2  # the tube binds: a wrong model takes the output out
    assert outside(ys).max() > 20 * NU


def test_with_one_plant_and_no_noise_the_robust_iterates_are_the_nominal_ones():
    # a set of one plant (the model itself), full steps: the robust rows are the nominal rows
    deltas, keys = draw(1)
    run = lambda pol: trials(pol, deltas[0], keys[0], jnp.asarray(NU))
    nominal, robust = run(policy(c=0.0)), run(policy(jaxilc.Uncertainty(G0), c=0.0))
    np.testing.assert_allclose(robust[1], nominal[1], rtol=0, atol=1e-12 * np.abs(nominal[1]).max())
    np.testing.assert_array_equal(robust[2], nominal[2])
    # the same through the model's own Jacobian at each input (jax.jacfwd, no kept set-up)
    model = policy().model
    one = run(jaxilc.SQPILC(problem(), model, step_size=1.0, uncertainty=jaxilc.Uncertainty()))
    np.testing.assert_allclose(one[1], nominal[1], rtol=0, atol=1e-12 * np.abs(nominal[1]).max())


def test_the_iterates_converge_to_a_neighbourhood_that_shrinks_with_the_noise():
    # a plant of the set, the noise bound kept at NU: noise-free the run settles on a fixed point;
    # with noise of amplitude a <= NU it ends within a neighbourhood of it that scales with a
    pol = policy(family(), eta0=0.7)
    deltas, keys = jnp.asarray([0.6, -0.4]), jax.random.key(3)
    _, clean, _ = trials(pol, deltas, keys, jnp.asarray(0.0))
    steps = np.linalg.norm(np.diff(np.asarray(clean), axis=0).reshape(12, -1), axis=1)
    assert steps[-1] < 1e-3 * steps[0]
    far = lambda a: np.abs(np.asarray(trials(pol, deltas, keys, jnp.asarray(a))[1][-1] - clean[-1])).max()
    big, small = far(NU), far(NU / 8)
    assert big < 0.05 * np.abs(np.asarray(clean[-1])).max()
    assert small < big / 3


def test_a_tube_narrower_than_twice_the_noise_bound_rejects_every_step_and_says_why():
    _ys, us, status = batch(policy(family(noise=0.0022)), n=2)
    assert np.all(np.asarray(status) == jaxilc.Status.ROBUST_INFEASIBLE)
    assert np.all(np.asarray(us) == 0.0)  # the input is repeated: no step is taken
    assert "uncertainty set" in jaxilc.Status.ROBUST_INFEASIBLE.message


def test_a_per_sample_bound_on_a_trust_region_keeps_the_output_inside():
    # the family bounded elementwise, W = sum_i |G_i| (looser than its vertices), steps |d| <= rho
    W = np.abs(DIRECTIONS).sum(0)
    ys, us, status = batch(policy(jaxilc.Uncertainty(G0, W=W, noise=NU, trust_region=0.004), eta0=0.8))
    assert np.all(np.asarray(status) == jaxilc.Status.SOLVED)
    assert outside(ys).max() <= 0.0
    assert np.abs(np.diff(np.asarray(us), axis=1)).max() <= 0.004 * (1 + 1e-9)


def test_an_estimate_from_trials_covers_the_errors_it_saw():
    deltas, keys = draw(1)
    ys, us, _ = trials(policy(), deltas[0], keys[0], jnp.asarray(NU))
    est = jaxilc.estimate_uncertainty(us, ys, G0, noise=NU, safety=1.0)
    steps = np.diff(np.asarray(us), axis=0)
    errors = np.diff(ys, axis=0) - (steps.reshape(12, -1) @ G0.T).reshape(12, N, 2)
    rho = np.abs(steps).max(axis=(0, 1))
    scale = np.abs(steps / rho).max(axis=(1, 2))
    np.testing.assert_allclose(est.trust_region, rho, rtol=1e-12)
    want = (np.maximum(np.abs(errors) - 2 * NU, 0) / scale[:, None, None]).max(axis=(0, 1))
    np.testing.assert_allclose(est.remainder, want, rtol=1e-12)
    # every sample meets the bound the robust rows assume: |e_k| <= 2 nu + s_k r
    assert np.all(np.abs(errors) <= 2 * NU + scale[:, None, None] * np.asarray(est.remainder) * (1 + 1e-12))
    assert np.allclose(jaxilc.estimate_uncertainty(us, ys, G0, noise=NU, safety=2.0).remainder, 2 * est.remainder)
    # a function of u for the Jacobian gives the same; without a noise bound the noise is in r
    same = jaxilc.estimate_uncertainty(us, ys, lambda u: jnp.asarray(G0), noise=NU)
    np.testing.assert_allclose(same.remainder, 1.5 * est.remainder, rtol=1e-12)
    wide = jaxilc.estimate_uncertainty(us, ys, G0, safety=1.0)
    np.testing.assert_allclose(wide.remainder, (np.abs(errors) / scale[:, None, None]).max(axis=(0, 1)), rtol=1e-12)
    per_sample = jaxilc.estimate_uncertainty(us, ys, G0, noise=NU, safety=1.0, per_sample=True)
    assert per_sample.remainder.shape == (N, 2)
    np.testing.assert_allclose(per_sample.remainder.max(axis=0), est.remainder, rtol=1e-12)


def test_a_study_sweeps_the_noise_bound_through_the_policy():
    plant = lambda u: (jnp.asarray(G0 + DIRECTIONS[0]) @ u.ravel()).reshape(u.shape)
    res = jaxilc.study(policy(family()), plant, jnp.zeros((N, 2)), iterations=4, realizations=2,
                       over=(lambda p: p.uncertainty.noise, jnp.asarray([0.0, 2e-5])), noise_std=0.0)
    assert np.all(np.asarray(res.result.status) == jaxilc.Status.SOLVED)
    assert not np.allclose(res.result.u[0], res.result.u[1])  # the bound reached the QP


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"noise": -1.0}, "noise must be non-negative"),
        ({"W": np.ones((N * 2, N * 2))}, "needs a trust_region"),
        ({"directions": np.zeros((5, N * 2, N * 2))}, "at most 4"),
        ({"G0": np.zeros((N * 2 + 1, N * 2))}, r"uncertainty G0 has shape \(49, 48\)"),
        ({"noise": np.zeros(3)}, "noise has 3 axes"),
        ({"trust_region": 0.0}, "trust_region must be positive"),
        ({"trust_region": np.inf}, "trust_region contains NaN or inf"),
    ],
)
def test_bad_uncertainty_names_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        policy(jaxilc.Uncertainty(**kwargs))


def test_uncertainty_needs_a_workspace_and_the_condensed_form():
    free = jaxilc.TrackingProblem(circle(radius=0.002), DT)
    with pytest.raises(ValueError, match="the problem has none"):
        jaxilc.SQPILC(free, lambda u: u, uncertainty=jaxilc.Uncertainty())
    with pytest.raises(ValueError, match="formulation='condensed'"):
        jaxilc.SQPILC(problem(), lambda u: u, formulation="full", uncertainty=jaxilc.Uncertainty())
    with pytest.raises(ValueError, match="must be a jaxilc.Uncertainty"):
        jaxilc.SQPILC(problem(), lambda u: u, uncertainty=1e-5)


OUTWARD = np.where(np.asarray(circle(radius=0.002)) > ((LOWER + UPPER) / 2)[None], 1.0, -1.0)


@eqx.filter_jit
def adversarial_trials(policy, r, key):
    """12 trials on a machine that answers a step ``d`` with ``G0 d`` plus an error of the
    set's largest size, ``s(d) r`` with ``s(d) = max|d| / rho``, pushed towards the nearer edge of
    the tube, and noise uniform on ``[-NU, NU]``."""
    rho = policy.uncertainty.trust_region
    keys = jax.random.split(key, 13)
    noise = lambda k: NU * jax.random.uniform(k, (N, 2), minval=-1.0, maxval=1.0)
    u0 = jnp.zeros((N, 2))
    f0 = jnp.zeros((N, 2))

    def trial(carry, k):
        state, f, y = carry
        state, info = policy.update(state, y)
        d = policy.input(state) - carry[0].u
        f = f + (jnp.asarray(G0) @ d.ravel()).reshape(d.shape) + jnp.max(jnp.abs(d)) / rho * r * OUTWARD
        y = f + noise(k)
        return (state, f, y), (y, policy.input(state), info.status)

    y0 = f0 + noise(keys[0])
    _, (ys, us, status) = jax.lax.scan(trial, (policy.init(u0, y0), f0, y0), keys[1:])
    return jnp.concatenate([y0[None], ys]), jnp.concatenate([u0[None], us]), status


def test_a_remainder_wider_than_the_tube_shortens_the_steps_instead_of_stopping():
    # at a step of the trust region's size the margin 2 nu + r is wider than half the tube: a
    # constant margin rejects every step, the scaled one takes short steps and stays inside
    r, rho = 0.0025, 0.01
    assert 2 * (2 * NU + r) > (UPPER - LOWER).min()
    ys, us, status = adversarial_trials(policy(jaxilc.Uncertainty(G0, remainder=r, noise=NU, trust_region=rho)),
                                        r, jax.random.key(5))
    assert np.all(np.asarray(status) == jaxilc.Status.SOLVED)
    assert outside(ys).max() <= 0.0
    rms = [float(problem().rms(y)) for y in np.asarray(ys)[[0, -1]]]
    assert rms[1] < 0.5 * rms[0]  # it learns
    steps = np.abs(np.diff(np.asarray(us), axis=0)).max(axis=(1, 2))
    assert steps.max() < 0.9 * rho  # shorter than the trust region allows: the margin is what binds
    constant = batch(policy(jaxilc.Uncertainty(G0, remainder=r, noise=NU)), n=1)[2]
    assert np.all(np.asarray(constant) == jaxilc.Status.ROBUST_INFEASIBLE)


def test_the_scaled_robust_qp_agrees_with_proxsuite():
    pol = policy(jaxilc.Uncertainty(G0, DIRECTIONS, remainder=2e-4, noise=NU, trust_region=0.004), eta0=0.7)
    u0 = jnp.zeros((N, 2))
    state = pol.init(u0, pol.model(u0))
    state, _ = pol.update(state, pol.model(u0))
    y = pol.model(pol.input(state)) * 1.1  # a machine 10 % stronger than the model
    ours, status, _ = pol.solve_subproblem(state, y)
    reference, ref_status, _ = pol.solve_subproblem(state, y, solver=jaxilc.QPSolver("proxsuite"))
    assert int(status) == int(ref_status) == jaxilc.Status.SOLVED
    np.testing.assert_allclose(ours.du, reference.du, rtol=0, atol=1e-7 * np.abs(reference.du).max())
    np.testing.assert_allclose(ours.lam, reference.lam, rtol=0, atol=1e-5 * np.abs(reference.lam).max())


def test_a_policy_with_another_noise_bound_is_refused_the_state(tmp_path):
    """The set is part of the policy's parameters: a state saved by one robust policy is
    refused by one with another noise bound (the contract itself: tests/test_contract.py)."""
    make = lambda nu: policy(family(noise=nu, remainder=1e-4, trust_region=0.004), eta0=0.8)
    pol, u0 = make(NU), jnp.zeros((N, 2))
    jaxilc.save_state(tmp_path / "s.npz", pol, pol.init(u0, pol.model(u0)))
    jaxilc.load_state(tmp_path / "s.npz", make(NU))
    with pytest.raises(ValueError, match="other parameters"):
        jaxilc.load_state(tmp_path / "s.npz", make(2 * NU))


def test_the_gradient_through_a_robust_run_matches_finite_differences():
    """What ``jaxilc.tune`` needs: d(final rms)/dη0 through three robust steps (the QP's
    VJP over the step scale included) equals a central difference."""
    G = jnp.asarray(G0 + 0.5 * DIRECTIONS[0])
    machine = lambda u: (G @ u.ravel()).reshape(u.shape)
    unc = family(remainder=1e-4, trust_region=0.004)

    def final_rms(eta0):
        result = jaxilc.run(policy(unc, eta0=eta0), machine, jnp.zeros((N, 2)), 3)
        return result.rms[-1], result.status

    (_, status), grad = jax.value_and_grad(final_rms, has_aux=True)(0.8)
    assert np.all(np.asarray(status) == jaxilc.Status.SOLVED)
    h = 1e-5
    fd = (final_rms(0.8 + h)[0] - final_rms(0.8 - h)[0]) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)
