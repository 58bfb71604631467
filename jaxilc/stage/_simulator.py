r"""A physics-based simulator of a 2-axis precision motion stage (the case study's "machine").

Two axes in a gantry: the x carriage carries the y axis, so x moves ``m_x + m_y``. Each
axis is a ball-screw drive with a cascade controller tracking the reference ``u``
(position P with velocity feedforward, velocity PI with back-calculation anti-windup), an
amplifier current limit, a motor force constant that falls off towards the ends of the
travel, friction and cogging, and a lightly damped structural mode between drive and tool
tip:

.. math::

    v_{ref} &= K_p (u - q) + \dot u, \qquad
    c = K_v (v_{ref} - v) + K_i\, \iota + \hat F_c \tanh(\dot u / v_\epsilon), \qquad
    F = k(q)\, \frac{c}{(1 + (c / F_{max})^4)^{1/4}}, \quad k(q) = 1 - \gamma (q / q_{half})^2 \\
    \dot\iota &= (v_{ref} - v) + \frac{F / k(q) - c}{K_i\, T_{aw}} \\
    m\,\ddot q &= F - b\,v - \phi_{F_c, F_s}(v)
        - F_{cog}\sin(2\pi q / \lambda_{cog}) + m_t (\omega_s^2 \delta + 2\zeta_s\omega_s\dot\delta)
        + \kappa\, m\, \ddot q_{other} \\
    \ddot\delta &= -\omega_s^2 \delta - 2\zeta_s\omega_s\dot\delta - \ddot q
        - \phi_{F_{c,t}, F_{s,t}}(v + \dot\delta) / m_t, \qquad
    \phi_{F_c, F_s}(v) = \big(F_c + (F_s - F_c)e^{-(v/v_{st})^2}\big)\tanh(v / v_\epsilon) \\
    y_x &= q_x + \delta_x + \tfrac12 \beta_y q_y^2 + \alpha_x\, q_y\, \ddot q_x, \qquad
    y_y = q_y + \delta_y + \tfrac12 \beta_x q_x^2 + \alpha_y\, q_x\, \ddot q_y

(:math:`\dot u` the backward difference of the reference; :math:`\hat F_c` the controller's
friction feed-forward, 0 as shipped; :math:`m_t` the tool mass beyond
the mode's compliance, 0 as shipped: the mode is then a one-way deflection of the tip, with
no reaction on the drive and no friction of its own), integrated with ``substeps``
semi-implicit Euler steps inside each sample, the reference held constant over a sample.
The output is the tool tip at the end of each sample; the stage starts at rest at ``u[0]``.

The nonlinearity that a linear model cannot follow is mostly the friction of the ball
screw and its guides (Coulomb 13.5 N on x, 9.5 N on y, a Stribeck peak above it, the sign
smoothed over 5 mm/s, which stands in for the pre-sliding regime) against a conservatively
tuned position loop (:math:`K_p` = 50 1/s): each reversal and each start from rest leaves
a transient of some hundred micrometres that the integrator removes over tens of
milliseconds. The geometric terms are small, as on a real stage: the guideways' bow
:math:`\beta` (0.2 and 0.15 1/m: 10 and 7.5 µm at the ends of the travel) and an Abbe
error :math:`\alpha` of the beam's yaw under acceleration (2e-4 s²: 6 µm at 10 mm and
3 m/s²). docs/case_study.md tabulates every term with its size and origin.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._checks import as_array, check_int

DT = 1 / 400  # sample time of the stage, s
STROKE_HALF = 0.01  # m, half the travel of each axis
ANTI_WINDUP = 0.01  # s, time constant of the velocity integrator's back-calculation


class StageParams(NamedTuple):
    """Simulator parameters, SI units; per-axis fields are ``(x, y)`` pairs."""

    mass: tuple = (4.0, 2.5)  #: moving mass of each carriage alone, kg (x also carries y)
    kp: tuple = (50.0, 55.0)  #: position-loop gain, 1/s
    kv: tuple = (350.0, 220.0)  #: velocity-loop gain, N s/m
    ki: tuple = (4.0e3, 2.5e3)  #: velocity-loop integral gain, N/m
    force_max: tuple = (30.0, 15.0)  #: amplifier's peak force (current limit), N
    force_constant_drop: tuple = (0.1, 0.1)  #: motor force constant lost at the ends of the travel, fraction
    viscous: tuple = (8.0, 6.0)  #: viscous friction, N s/m
    coulomb: tuple = (13.5, 9.5)  #: Coulomb friction, N
    stiction: tuple = (17.5, 12.5)  #: static (Stribeck peak) friction, N
    stribeck_velocity: tuple = (0.01, 0.01)  #: Stribeck velocity, m/s
    smooth_velocity: tuple = (5e-3, 5e-3)  #: velocity scale of the smooth sign, m/s
    cogging: tuple = (0.4, 0.3)  #: cogging force amplitude, N
    cogging_pitch: tuple = (0.016, 0.016)  #: cogging period in position, m
    mode_frequency: tuple = (2 * np.pi * 110.0, 2 * np.pi * 140.0)  #: structural mode, rad/s
    mode_damping: tuple = (0.03, 0.04)  #: structural mode damping ratio
    coupling: tuple = (0.01, 0.02)  #: cross-axis acceleration coupling (x<-y, y<-x)
    bow: tuple = (0.2, 0.15)  #: guideway curvature, 1/m: the x guide bends the tip in y, the y guide in x
    abbe: tuple = (2e-4, 1.5e-4)  #: yaw (Abbe) error per position of the other axis and acceleration, s^2
    tool_mass: tuple = (0.0, 0.0)  #: mass carried beyond the structural mode's compliance, kg (0: the mode is a one-way tip deflection, no reaction)
    tool_coulomb: tuple = (0.0, 0.0)  #: Coulomb friction of that mass's own guides, N (needs tool_mass > 0)
    tool_stiction: tuple = (0.0, 0.0)  #: its static (Stribeck peak) friction, N
    friction_feedforward: tuple = (0.0, 0.0)  #: the controller's Coulomb-friction feed-forward from the reference's velocity, N (0: none)
    substeps: int = 10  #: integration steps per sample


_POSITIVE = ("mass", "kp", "kv", "ki", "force_max", "stribeck_velocity", "smooth_velocity",
             "cogging_pitch", "mode_frequency", "mode_damping")
_NONNEGATIVE = ("force_constant_drop", "viscous", "coulomb", "stiction", "cogging", "tool_mass", "tool_coulomb",
                "tool_stiction", "friction_feedforward")  # bow and abbe may take either sign


def _checked(params: StageParams | None) -> StageParams:
    params = StageParams() if params is None else params
    if not isinstance(params, StageParams):
        raise ValueError(f"params must be a StageParams, got {type(params).__name__}")
    check_int(params.substeps, "params.substeps")
    values = {}
    for name in StageParams._fields[:-1]:
        arr = np.asarray(as_array(getattr(params, name), f"params.{name}", ndim=1))
        if arr.shape != (2,):
            raise ValueError(f"params.{name} must have one value per axis (x, y), got {arr.shape}")
        if name in _POSITIVE and np.any(arr <= 0):
            raise ValueError(f"params.{name} must be positive, got {arr}")
        if name in _NONNEGATIVE and np.any(arr < 0):
            raise ValueError(f"params.{name} must be non-negative, got {arr}")
        values[name] = arr
    for prefix in ("", "tool_"):
        if np.any(values[prefix + "stiction"] < values[prefix + "coulomb"]):
            raise ValueError(f"params.{prefix}stiction must be at least params.{prefix}coulomb")
    if np.any((values["tool_stiction"] > 0) & (values["tool_mass"] == 0)):
        raise ValueError("params.tool_coulomb/tool_stiction need a positive params.tool_mass on that axis")
    if np.any(np.abs(values["coupling"]) >= 0.5):
        raise ValueError(f"params.coupling must be below 0.5 in magnitude, got {values['coupling']}")
    h = DT / params.substeps
    if np.any(values["mode_frequency"] * h > 0.5):
        raise ValueError(
            f"params.mode_frequency too high for {params.substeps} substeps: raise params.substeps"
        )
    params = StageParams(**{k: jnp.asarray(v) for k, v in values.items()}, substeps=params.substeps)
    _check_stable(params)
    return params


def _friction(p: StageParams, coulomb, stiction, v):
    """Coulomb friction with a Stribeck peak, its sign smoothed over ``p.smooth_velocity``."""
    return (coulomb + (stiction - coulomb) * jnp.exp(-((v / p.stribeck_velocity) ** 2))) * jnp.tanh(v / p.smooth_velocity)


def _substep(params: StageParams, state, u, u_dot):
    q, v, integ, d, d_dot, _ = state
    p = params
    h = DT / p.substeps
    moving = p.mass + jnp.array([p.mass[1], 0.0])
    v_ref = p.kp * (u - q) + u_dot
    err = v_ref - v
    command = p.kv * err + p.ki * integ + p.friction_feedforward * jnp.tanh(u_dot / p.smooth_velocity)
    x = command / p.force_max
    gain = 1.0 - p.force_constant_drop * (q / STROKE_HALF) ** 2
    limited = p.force_max * x / (1.0 + x**4) ** 0.25  # the amplifier's current limit, rounded
    force = gain * limited
    cog = p.cogging * jnp.sin(2 * jnp.pi * q / p.cogging_pitch)
    mode = p.mode_frequency**2 * d + 2 * p.mode_damping * p.mode_frequency * d_dot  # restoring, per unit tool mass
    acc_own = (force - p.viscous * v - _friction(p, p.coulomb, p.stiction, v) - cog + p.tool_mass * mode) / moving
    acc = acc_own + p.coupling * acc_own[::-1]
    v_next = v + h * acc
    tool_friction = _friction(p, p.tool_coulomb, p.tool_stiction, v + d_dot) / jnp.where(p.tool_mass > 0, p.tool_mass, 1.0)
    d_acc = -mode - acc - tool_friction
    d_dot_next = d_dot + h * d_acc
    integ_dot = err + (limited - command) / (p.ki * ANTI_WINDUP)  # back-calculation while limited
    return (q + h * v_next, v_next, integ + h * integ_dot, d + h * d_dot_next, d_dot_next, acc)


def _tool_tip(params: StageParams, state):
    q, _, _, d, _, acc = state
    other = q[::-1]
    return q + d + 0.5 * params.bow[::-1] * other**2 + params.abbe * other * acc


def _check_stable(params: StageParams) -> None:
    """The closed loop linearised at rest must be stable (spectral radius below one)."""
    zero = jnp.zeros(2)
    state = (zero,) * 6

    def flat_step(x):
        s = tuple(x.reshape(6, 2))
        return jnp.stack(_substep(params, s, zero, zero)).ravel()

    J = np.asarray(jax.jacfwd(flat_step)(jnp.stack(state).ravel()))
    radius = np.abs(np.linalg.eigvals(J)).max()
    if not radius < 1.0:
        raise ValueError(
            f"params give an unstable closed loop (spectral radius {radius:.6f} >= 1 per substep): "
            "lower params.kp/kv/ki or raise params.substeps"
        )


def checked_plant(fn, what: str):
    """``fn`` with its input checked: ``u`` must be a finite ``(N, 2)`` array (NaN is caught
    where ``u`` is concrete; a traced ``u`` has its shape checked)."""

    def plant(u):
        u = as_array(u, "u", ndim=2)
        if u.shape[1] != 2:
            raise ValueError(f"u must have shape (N, 2) for the {what}, got {u.shape}")
        return fn(u)

    plant.__doc__ = f"The {what}: ``u (N, 2) -> y (N, 2)``, metres."
    return plant


def simulator(params: StageParams | None = None):
    """The high-fidelity stage: a pure function ``u (N, 2) -> y (N, 2)``, metres.

    ``params`` is a :class:`StageParams` (defaults when ``None``), checked here once.
    """
    params = _checked(params)

    def plant(u):
        u_prev = jnp.concatenate([u[:1], u[:-1]])
        u_dot = (u - u_prev) / DT

        def sample(state, inputs):
            u_k, du_k = inputs
            state = jax.lax.fori_loop(0, params.substeps, lambda _, s: _substep(params, s, u_k, du_k), state)
            return state, _tool_tip(params, state)

        zero = jnp.zeros_like(u[0])
        _, y = jax.lax.scan(sample, (u[0], zero, zero, zero, zero, zero), (u, u_dot))
        return y

    return checked_plant(plant, "stage simulator")
