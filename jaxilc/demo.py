r"""A small nonlinear 2-axis servo plant and target, for the demo and the benchmarks.

Each axis is a position loop tracking the reference ``u`` (natural frequency
:math:`\omega_n`, damping :math:`\zeta`) driving a mass with smooth Coulomb friction
:math:`f_c \tanh(v / v_s)`; the y axis feels ``coupling`` times the x acceleration.
Semi-implicit Euler at the sample time ``dt``:

.. math::

    a_k = \omega_n^2 (u_k - x_k) - 2\zeta\omega_n v_k - f_c \tanh(v_k / v_s),\quad
    v_{k+1} = v_k + dt\, a_k,\quad x_{k+1} = x_k + dt\, v_{k+1},\quad y_k = x_k .

With ``friction = 0`` the plant is linear (a constant Jacobian).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def servo_plant(
    dt: float = 1 / 400,
    *,
    omega_n: float = 2 * np.pi * 12.0,
    zeta: float = 0.6,
    friction: float = 0.4,
    v_s: float = 0.005,
    coupling: float = 0.02,
):
    """A pure function ``u (N, 2) -> y (N, 2)`` (metres); starts at rest at ``u[0]``."""

    def plant(u):
        def tick(carry, u_k):
            x, v = carry
            a = omega_n**2 * (u_k - x) - 2 * zeta * omega_n * v - friction * jnp.tanh(v / v_s)
            a = a.at[1].add(coupling * a[0])
            v_next = v + dt * a
            return (x + dt * v_next, v_next), x

        _, y = jax.lax.scan(tick, (u[0], jnp.zeros_like(u[0])), u)
        return y

    return plant


def lissajous_target(n: int = 314, dt: float = 1 / 400, radius: float = 0.005) -> jax.Array:
    """A figure-eight of ``radius`` metres traced once in ``n`` samples, shape ``(n, 2)``."""
    t = jnp.arange(n) * dt
    w = 2 * jnp.pi / (n * dt)
    return radius * jnp.stack([jnp.sin(w * t), 0.5 * jnp.sin(2 * w * t)], axis=1)


def main(iterations: int = 10, noise_std: float = 1e-6, seed: int = 0) -> None:
    """Learn to track the figure-eight on the nonlinear plant with a linear model."""
    import jaxilc

    dt = 1 / 400
    target = lissajous_target(dt=dt)
    problem = jaxilc.TrackingProblem(
        target, dt, Qa=1e6, Ra=1e-2, v_max=2.0, a_max=2.0, j_max=500.0, workspace=(-0.01, 0.01)
    )
    plant = servo_plant(dt)
    model = servo_plant(dt, friction=0.0, coupling=0.0)
    policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(1.0, 0.5))
    run = jax.jit(
        lambda key: jaxilc.run(policy, plant, target, iterations, key=key, noise_std=noise_std)
    )
    result = run(jax.random.key(seed))
    print(f"SQP-ILC demo: nonlinear 2-axis servo, linear model, N={target.shape[0]}, noise {noise_std * 1e6:g} um")
    print(" iter   rms [um]   step norm [um]   status")
    for k in range(iterations + 1):
        norm = f"{1e6 * float(result.step_norm[k - 1]):14.3f}" if k else " " * 14
        status = jaxilc.Status(int(result.status[k - 1])).name if k else ""
        print(f" {k:4d} {1e6 * float(result.rms[k]):10.3f}   {norm}   {status}")
