"""Bad input gets a ValueError that names the argument, before any tracing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxilc

TARGET = jnp.zeros((10, 2))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"target": jnp.zeros(10)}, "target"),
        ({"target": jnp.zeros((2, 2))}, "target"),
        ({"target": TARGET.at[0, 0].set(jnp.nan)}, "target"),
        ({"dt": 0.0}, "dt"),
        ({"dt": -0.1}, "dt"),
        ({"dt": float("inf")}, "dt"),
        ({"Qa": -1.0}, "Qa"),
        ({"Qa": [1.0, -1.0]}, "Qa"),
        ({"Qa": [1.0, 2.0, 3.0]}, "Qa"),
        ({"Qa": [[1.0, 2.0], [2.0, 1.0]]}, "Qa"),
        ({"Qa": [[1.0, 0.5], [0.0, 1.0]]}, "Qa"),
        ({"Qa": np.inf}, "Qa"),
        ({"Ra": -1e-2}, "Ra"),
        ({"Ra": np.nan}, "Ra"),
        ({"v_max": -1.0}, "v_max"),
        ({"a_max": 0.0}, "a_max"),
        ({"j_max": [1.0, np.nan]}, "j_max"),
        ({"a_max": [1.0, 2.0], "j_max": [1.0, 2.0, 3.0]}, "axes"),
        ({"workspace": (1.0,)}, "workspace"),
        ({"workspace": (1.0, -1.0)}, "workspace"),
        ({"workspace": (0.0, 0.0)}, "workspace"),
        ({"workspace": ([-1.0, -1.0, -1.0], 1.0)}, "workspace lower"),
        ({"workspace": (0.5, 1.0)}, "target leaves the workspace"),
    ],
)
def test_tracking_problem_rejects(kwargs, match):
    args = {"target": TARGET, "dt": 0.1}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        jaxilc.TrackingProblem(args.pop("target"), args.pop("dt"), **args)


def test_float64_switched_off_again_is_refused_by_name():
    policy = jaxilc.SQPILC(jaxilc.TrackingProblem(TARGET, 0.1, a_max=1.0), lambda u: u, step_size=1.0)
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(RuntimeError, match="jax_enable_x64 is off"):
            jaxilc.TrackingProblem(jnp.zeros((10, 2)), 0.01)
        with pytest.raises(RuntimeError, match="jax_enable_x64 is off"):
            policy.init(TARGET, TARGET)
    finally:
        jax.config.update("jax_enable_x64", True)


def test_infinite_limits_and_unbounded_workspace_axes_are_allowed():
    prob = jaxilc.TrackingProblem(TARGET, 0.1, v_max=[1.0, np.inf], workspace=([-1.0, -np.inf], [1.0, np.inf]))
    assert prob.n_inputs == 2


@pytest.fixture
def problem():
    return jaxilc.TrackingProblem(TARGET, 0.1, a_max=1.0)


def identity(u):
    return u


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"hessian": "newton"}, "hessian"),
        ({"formulation": "sparse"}, "formulation"),
        ({"solver": "no-such-solver"}, "solver"),
        ({"solver": 3}, "solver"),
        ({"step_size": -1.0}, "step_size"),
        ({"step_size": 0.0}, "step_size"),
        ({"tol": -1.0}, "tol"),
        ({"jacobian": "central"}, "jacobian"),
    ],
)
def test_policy_rejects(problem, kwargs, match):
    with pytest.raises(ValueError, match=match):
        jaxilc.SQPILC(problem, identity, **kwargs)


def test_policy_rejects_bad_problem_and_model(problem):
    with pytest.raises(ValueError, match="problem"):
        jaxilc.SQPILC("problem", identity)
    with pytest.raises(ValueError, match="model"):
        jaxilc.SQPILC(problem, "model")


@pytest.mark.parametrize(
    "eta0,c,match", [(0.0, 0.5, "eta0"), (-1.0, 0.5, "eta0"), (1.0, -0.5, "c"), (np.nan, 0.5, "eta0"), ([1.0], 0.5, "eta0")]
)
def test_power_decay_rejects(eta0, c, match):
    with pytest.raises(ValueError, match=match):
        jaxilc.power_decay(eta0, c)


def test_solver_settings_rejected():
    with pytest.raises(ValueError, match="eps_abs"):
        jaxilc.QPSolver(eps_abs=0.0, eps_rel=0.0)
    with pytest.raises(ValueError, match="max_iter"):
        jaxilc.QPSolver(max_iter=0)


@pytest.mark.parametrize(
    "u0,plant,kwargs,match",
    [
        (jnp.zeros((9, 2)), identity, {}, "u0 has 9 samples"),
        (jnp.zeros(10), identity, {}, "u0"),
        (TARGET.at[3, 1].set(jnp.inf), identity, {}, "u0"),
        (jnp.zeros((10, 3)), lambda u: u, {}, "model output"),
        (TARGET, lambda u: u[:, :1], {}, "plant output"),
        (TARGET, "plant", {}, "plant"),
        (TARGET, identity, {"noise_std": -1.0}, "noise_std"),
        (TARGET, identity, {"noise_std": 1e-3}, "key"),
        (TARGET, identity, {"iterations": 0}, "iterations"),
        (TARGET, identity, {"iterations": 2.5}, "iterations"),
    ],
)
def test_run_rejects(problem, u0, plant, kwargs, match):
    policy = jaxilc.SQPILC(problem, identity)
    iterations = kwargs.pop("iterations", 2)
    with pytest.raises(ValueError, match=match):
        jaxilc.run(policy, plant, u0, iterations, **kwargs)


def test_init_and_step_reject_wrong_shapes(problem):
    policy = jaxilc.SQPILC(problem, identity)
    with pytest.raises(ValueError, match="y0"):
        policy.init(TARGET, jnp.zeros((10, 3)))
    state = policy.init(TARGET, TARGET)
    with pytest.raises(ValueError, match="y"):
        policy.step(state, jnp.zeros((9, 2)))


def test_input_axes_must_match_per_axis_settings():
    prob = jaxilc.TrackingProblem(TARGET, 0.1, a_max=[1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="u0 has 2 axes"):
        jaxilc.run(jaxilc.SQPILC(prob, identity), identity, TARGET, 1)


def test_shape_errors_say_what_was_expected_and_the_likely_fix(problem):
    """A transposed or 1-D trajectory and a missing state get messages that name the
    expected (N, m) shape and suggest the fix."""
    long = jnp.zeros((500, 3))
    with pytest.raises(ValueError, match=r"\(N, m\).*transposed\? pass target\.T"):
        jaxilc.TrackingProblem(long.T, 0.01)
    with pytest.raises(ValueError, match=r"target must be an \(N, m\) array.*target\[:, None\]"):
        jaxilc.TrackingProblem(jnp.zeros(500), 0.01)
    policy = jaxilc.SQPILC(problem, identity)
    with pytest.raises(ValueError, match=r"u0 has 2 samples.*transposed\? pass u0\.T"):
        policy.init(TARGET.T, TARGET)
    with pytest.raises(ValueError, match=r"state must be the policy's state.*policy\.init\(u0, y0\)"):
        policy.step(None, TARGET)


def test_the_core_imports_no_flax():
    # docs/index.md: a lean install of the core needs no Flax
    import subprocess
    import sys

    code = "import sys, jaxilc; sys.exit('flax' in sys.modules or 'orbax' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
