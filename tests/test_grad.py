"""jax.grad through run() against central finite differences (float64, tight QP tolerance)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxilc
from jaxilc.demo import servo_plant

K = 3
SOLVERS = {"condensed": jaxilc.QPSolver("active_set"), "full": jaxilc.QPSolver("proxsuite", eps_abs=1e-12)}


@pytest.fixture
def setting(nonlinear_system):
    problem, plant, model = nonlinear_system
    # a model that is linear in its friction parameter, so we can differentiate w.r.t. it
    return problem, plant, model


def final_rms(problem, plant, model, *, eta0=0.7, c=0.5, qa=1e6, u0=None, formulation="condensed"):
    prob = jaxilc.TrackingProblem(problem.target, problem.dt, Qa=qa, Ra=1e-2, a_max=problem.a_max, j_max=problem.j_max)
    # the start as given (the target breaks the limits; its projection onto them is a
    # degenerate QP, whose derivative the active-set VJP misses: see SQPILC.first_input)
    policy = jaxilc.SQPILC(prob, model, step_size=jaxilc.power_decay(eta0, c), solver=SOLVERS[formulation],
                           formulation=formulation, feasible_start=False)
    u0 = prob.target if u0 is None else u0
    return jaxilc.run(policy, plant, u0, K).rms[-1]


def _check_against_fd(f, x0, steps, names):
    """jax.grad of ``f`` in every argument at ``x0`` against central differences (one
    compiled ``f`` and one compiled gradient serve every argument)."""
    grads = jax.grad(f, argnums=tuple(range(len(x0))))(*x0)
    for i, (h, name) in enumerate(zip(steps, names)):
        shifted = [list(x0), list(x0)]
        shifted[0][i] += h
        shifted[1][i] -= h
        fd = (f(*shifted[0]) - f(*shifted[1])) / (2 * h)
        assert abs(float(fd)) > 0, name
        np.testing.assert_allclose(grads[i], fd, rtol=1e-4, err_msg=name)


def test_grad_of_final_rms_wrt_schedule_and_weight(setting):
    problem, plant, model = setting
    f = jax.jit(lambda eta0, c, qa: final_rms(problem, plant, model, eta0=eta0, c=c, qa=qa))
    _check_against_fd(f, (0.7, 0.5, 1e6), (1e-5, 1e-5, 10.0), ("eta0", "c", "qa"))


def test_grad_wrt_u0_and_model_parameter(setting):
    problem, plant, _ = setting
    direction = jnp.asarray(np.random.default_rng(0).standard_normal(problem.target.shape)) * 1e-4

    @jax.jit
    def f(t, fc):  # the start moved along a direction, and the model's friction
        model = servo_plant(problem.dt, omega_n=2 * np.pi * 8.0, friction=fc, v_s=0.01, coupling=0.0)
        return final_rms(problem, plant, model, u0=problem.target + t * direction)

    _check_against_fd(f, (0.0, 0.2), (1e-3, 1e-5), ("u0", "friction"))


def test_grad_through_the_full_form_matches_condensed(setting):
    problem, plant, model = setting
    grads = [jax.grad(lambda e, f=f: final_rms(problem, plant, model, eta0=e, formulation=f))(0.7)
             for f in ("condensed", "full")]
    np.testing.assert_allclose(grads[0], grads[1], rtol=1e-5)
