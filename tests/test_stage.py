"""The case study's simulator, target and problem (jaxilc.stage)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxilc
from jaxilc import stage


@pytest.fixture(scope="module")
def plant():
    return jax.jit(stage.simulator())


def test_letter_r_is_a_closed_lap_at_constant_speed_inside_the_workspace():
    xi = np.asarray(stage.letter_r())
    assert xi.shape == (314, 2)
    lap = np.vstack([xi, xi[:1]])
    chords = np.linalg.norm(np.diff(lap, axis=0), axis=1)
    step = np.median(chords)
    # equal arc length between samples: chords equal it on straights, are shorter only
    # where a sample interval straddles a sharp corner (at worst by 1/sqrt(2))
    assert np.all(chords <= step * (1 + 1e-9))
    assert np.all(chords >= step / np.sqrt(2) - 1e-12)
    assert np.mean(np.isclose(chords, step, rtol=1e-6)) > 0.85
    assert 0.01 < np.ptp(xi, axis=0).max() < 0.02  # one to two centimetres
    lo, hi = (np.asarray(b) for b in stage.WORKSPACE)
    assert np.all((xi > lo) & (xi < hi))


def test_letter_r_corners_make_the_limits_bind():
    problem = stage.problem()
    assert problem.n_samples == 314 and problem.dt == 1 / 400
    acc = np.abs(np.asarray(problem.difference(problem.target, 2))).max()
    jerk = np.abs(np.asarray(problem.difference(problem.target, 3))).max()
    assert acc > float(problem.a_max) and jerk > float(problem.j_max)
    with pytest.raises(ValueError, match="n"):
        stage.letter_r(3)


def test_simulator_shapes_determinism_and_error_scale(plant):
    xi = stage.target()
    y1, y2 = plant(xi), plant(xi)
    assert y1.shape == (314, 2)
    np.testing.assert_array_equal(y1, y2)
    err = np.linalg.norm(np.asarray(y1 - xi), axis=1)
    # tracking the letter at its speed: tens to hundreds of micrometres
    assert 20e-6 < np.sqrt(np.mean(err**2)) < 1e-3


def test_simulator_removes_friction_in_steady_motion_but_not_at_reversals(plant):
    # a slow ramp out and back: in steady motion the integrators cancel friction (and
    # viscous drag), so the tip settles onto the reference; the start from rest and the
    # reversal leave transients of the order of the friction over the loop's stiffness,
    # F_c / (K_p K_v), which die out within a second
    t = np.arange(1600) * stage.DT
    ramp = np.minimum(t, 4.0 - t) * 2.5e-3  # 2.5 mm/s out for 2 s, then back
    u = jnp.asarray(np.stack([ramp - 2.5e-3, 0.5 * ramp], 1))
    err = np.abs(np.asarray(plant(u) - u))
    p = stage.StageParams()
    stiffness = p.kp[0] * p.kv[0]
    assert 0.1 * p.coulomb[0] / stiffness < err[:200, 0].max() < 3 * p.stiction[0] / stiffness
    assert err[600:780].max() < 10e-6  # steady motion, the reversal at sample 800 still ahead
    assert 0.1 * p.coulomb[0] / stiffness < err[800:900, 0].max() < 3 * p.stiction[0] / stiffness
    assert err[1400:1580].max() < 10e-6


def test_a_tool_carriage_on_the_compliance_lags_by_its_friction_over_the_stiffness():
    # a tool mass m_t beyond the mode's compliance k = m_t w^2, on guides of its own: in
    # steady motion the drive's integrator takes the spring's load and the spring holds the
    # tool's friction, so the tool lags the drive by phi(v) / k, the other way after the
    # reversal (lost motion 2 phi(v) / k). The drive itself lags a ramp by its sample delay
    # alone once the force constant's drop, cogging and the amplifier's rounded limit are
    # out of the way: the same run without the tool's friction gives that lag.
    p = stage.StageParams(tool_mass=(1.5, 1.0), tool_coulomb=(6.0, 0.0), tool_stiction=(7.5, 0.0),
                          mode_frequency=(2 * np.pi * 20.0, 2 * np.pi * 140.0), mode_damping=(0.1, 0.04),
                          bow=(0.0, 0.0), force_constant_drop=(0.0, 0.0), cogging=(0.0, 0.0), force_max=(1e4, 1e4))
    v = 0.02
    t = np.arange(800) * stage.DT
    ramp = (np.minimum(t, 1.6 - t) - 0.4) * v  # 20 mm/s from -8 to +8 mm in 0.8 s, then back
    u = jnp.asarray(np.stack([ramp, np.zeros_like(ramp)], 1))

    def error(params):
        return np.asarray(jax.jit(stage.simulator(params))(u) - u)[:, 0]

    drive = error(p._replace(tool_coulomb=(0.0, 0.0), tool_stiction=(0.0, 0.0)))
    tool = error(p) - drive
    friction = (6.0 + 1.5 * np.exp(-((v / p.stribeck_velocity[0]) ** 2))) * np.tanh(v / p.smooth_velocity[0])
    lag = friction / (p.tool_mass[0] * p.mode_frequency[0] ** 2)  # 0.25 mm
    np.testing.assert_allclose(tool[280:318], -lag, rtol=5e-3)  # the integrator still settling: 0.3 %
    np.testing.assert_allclose(tool[740:798], lag, rtol=5e-3)
    assert np.abs(drive[280:318]).max() < 0.3 * lag  # the sample delay: v dt = 50 um


def test_the_friction_feed_forward_takes_the_coulomb_friction_off_the_velocity_loop():
    # without the velocity loop's integrator (K_i -> 0) the drive lags a ramp at speed v by
    # the force its P loops must supply over their stiffness, (F_c tanh(v / v_eps) + b v) /
    # (K_p K_v), plus the sample delay; a feed-forward of F_c tanh(u' / v_eps) takes the
    # friction's share off, exactly in steady motion (u' = v), whatever the rest of the lag
    p = stage.StageParams(ki=(1e-6, 1e-6), stiction=(13.5, 9.5), bow=(0.0, 0.0), abbe=(0.0, 0.0),
                          force_constant_drop=(0.0, 0.0), cogging=(0.0, 0.0), force_max=(1e4, 1e4))
    v = np.array([0.02, -0.015])
    t = np.arange(400) * stage.DT
    u = jnp.asarray((t[:, None] - 0.5) * v)

    def error(params):
        return np.asarray(jax.jit(stage.simulator(params))(u) - u)

    plain, compensated = error(p), error(p._replace(friction_feedforward=p.coulomb))
    share = np.asarray(p.coulomb) * np.tanh(v / np.asarray(p.smooth_velocity)) / (np.asarray(p.kp) * np.asarray(p.kv))
    np.testing.assert_allclose(plain[300:] - compensated[300:], np.broadcast_to(-share, (100, 2)), rtol=1e-4)
    assert np.abs(share).min() > 0.5e-3  # F_c / (K_p K_v): 0.77 and 0.78 mm


def test_simulator_at_rest_shows_exactly_the_guideway_bow(plant):
    # held still (where cogging pulls), the integrator brings the carriages to the
    # reference, slowly against the friction (about 0.5 s per decade); the tool tip is then
    # off by the bow of the guideways alone
    p = stage.StageParams()
    rest = jnp.full((2400, 2), 2e-3)
    bow = jnp.asarray(0.5 * np.array([p.bow[1], p.bow[0]]) * 2e-3**2)[None, :]
    y = plant(rest)
    assert float(jnp.abs(y - rest - bow).max()) < 10e-6
    np.testing.assert_allclose(y[-50:] - rest[-50:], np.broadcast_to(bow, (50, 2)), rtol=0, atol=1e-10)
    flat = jax.jit(stage.simulator(p._replace(bow=(0.0, 0.0))))
    assert float(jnp.abs(flat(rest)[-50:] - rest[-50:]).max()) < 1e-10


def test_simulator_is_nonlinear_but_smooth(plant):
    t = np.arange(400) * stage.DT
    circle = jnp.asarray(np.stack([np.sin(2 * np.pi * t), np.cos(2 * np.pi * t) - 1], 1))
    # doubling a smooth motion does not double its deviation from the reference ...
    e1, e2 = (plant(a * circle) - a * circle for a in (1e-3, 2e-3))
    ratio = float(jnp.linalg.norm(e2) / jnp.linalg.norm(e1))
    assert abs(ratio - 2.0) > 0.1
    # ... but a tiny change of the motion changes the output smoothly (no jumps)
    e3 = plant(1.001e-3 * circle) - 1.001e-3 * circle
    assert float(jnp.abs(e3 - e1).max()) < 0.01 * float(jnp.abs(e1).max())


def test_simulator_jacobian_is_finite_and_matches_finite_differences():
    plant = stage.simulator()
    u = stage.letter_r(60)
    F = jaxilc.model_jacobian(plant, u)
    assert bool(jnp.all(jnp.isfinite(F)))
    direction = jnp.asarray(np.random.default_rng(0).standard_normal(u.shape)) * 1e-4
    h = 1e-5  # a 1 nm perturbation: the smooth friction is steep near zero velocity
    fd = (plant(u + h * direction) - plant(u - h * direction)) / (2 * h)
    np.testing.assert_allclose(F @ direction.ravel(), fd.ravel(), rtol=1e-5, atol=1e-5 * float(jnp.abs(fd).max()))


@pytest.mark.parametrize(
    "change,match",
    [
        ({"mass": (-1.0, 2.0)}, "params.mass"),
        ({"kv": (1e6, 1e6)}, "unstable"),
        ({"coulomb": (-0.1, 0.0)}, "params.coulomb"),
        ({"stiction": (1.0, 1.0)}, "stiction"),
        ({"tool_coulomb": (1.0, 0.0), "tool_stiction": (1.0, 0.0)}, "tool_mass"),
        ({"tool_mass": (1.0, 1.0), "tool_coulomb": (2.0, 0.0), "tool_stiction": (1.0, 0.0)}, "tool_stiction"),
        ({"substeps": 0}, "substeps"),
        ({"mode_frequency": (1e6, 1e6)}, "mode_frequency"),
        ({"kp": (1.0, 2.0, 3.0)}, "params.kp"),
        ({"ki": (np.nan, 1.0)}, "params.ki"),
    ],
)
def test_simulator_rejects_unphysical_parameters(change, match):
    with pytest.raises(ValueError, match=match):
        stage.simulator(stage.StageParams()._replace(**change))


def test_the_hammerstein_stage_is_its_formula():
    # y = u + h * (A tanh(du/dt / v_eps)), h of unit sum over 80 lags: at rest nothing, in a
    # steady ramp the offset A tanh(v / v_eps) once the ramp is 80 samples old, causal and odd
    A, v_eps = 600e-6, 5e-3
    plant = jax.jit(stage.hammerstein(A, v_eps))
    n, dt = 200, stage.DT
    rest = jnp.full((n, 2), 3e-3)
    np.testing.assert_array_equal(plant(rest), rest)
    v = jnp.array([2e-3, -7e-3])  # m/s
    start = 50
    u = rest + jnp.clip(jnp.arange(n) - start, 0, None)[:, None] * dt * v[None, :]
    offset = np.asarray(plant(u) - u)
    np.testing.assert_array_equal(offset[: start + 1], 0.0)
    np.testing.assert_allclose(offset[start + 80:], np.broadcast_to(A * np.tanh(v / v_eps), (n - start - 80, 2)),
                               rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(plant(-u) + u, -offset, atol=1e-18)
    bumped = u.at[120].add(1e-5)
    assert np.all(np.asarray(plant(bumped) - plant(u))[:120] == 0)
    np.testing.assert_array_equal(stage.plant("hammerstein")(u), plant(u))
    np.testing.assert_array_equal(stage.plant("precision")(u), stage.simulator()(u))


def test_stages_and_the_hammerstein_parameters_are_checked():
    for call in (lambda: stage.plant("ballscrew"), lambda: stage.load_model("lm", stage="ballscrew"),
                 lambda: stage.initial_input("refined", stage="ballscrew"), lambda: stage.machine("nl2", "ballscrew")):
        with pytest.raises(ValueError, match="stage must be one of"):
            call()
    for kwargs, name in (({"amplitude": 0.0}, "amplitude"), ({"hz": -1.0}, "hz"), ({"zeta": 1.0}, "zeta"),
                         ({"lags": 0}, "lags")):
        with pytest.raises(ValueError, match=name):
            stage.hammerstein(**kwargs)
