r"""The classic ILC laws behind the same :class:`Policy` interface as :class:`SQPILC`.

Each trial ``k`` measures :math:`y_k` at :math:`u_k`; with the error
:math:`e_k = \Xi - y_k` (flattened row-major, like every trajectory here) and
:math:`Q = I_N \otimes Q_a` the problem's output weight:

- :class:`GradientILC`: :math:`u_{k+1} = u_k + \beta\, F(u_k)^\top Q\, e_k`;
- :class:`NormOptimalILC`: :math:`u_{k+1} = \arg\min_u \|e_k - F(u - u_k)\|_Q^2
  + \|u - u_k\|_S^2 + \|u\|_R^2` (Amann, Owens & Rogers; with :math:`R` Norrlöf's form);
- :class:`HeuristicILC`: :math:`u_{k+1} = \mathcal Q(u_k + \mathcal L e_k)`, a PD-type
  learning filter :math:`\mathcal L` with a lead and a zero-phase low-pass :math:`\mathcal Q`.
- :class:`ModelFreeILC`: :class:`GradientILC`'s step with :math:`G^\top Q e_k` measured by a
  time-reversed probe experiment instead of a model.

None of them knows the input limits: their iterates may leave them (SQP-ILC's QP keeps
them). A measurement with NaN/inf is rejected as in SQP-ILC: the state stays, the status
says ``BAD_MEASUREMENT``. The state is :class:`LawState`; ``StepInfo.dp`` is zero (these laws
keep no output estimate), ``eta`` is 1 and ``qp_iterations`` 0.
"""

from __future__ import annotations

import abc
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxilc._checks import as_array, check_int, check_nonnegative, check_positive
from jaxilc._policy import (
    Plant,
    Policy,
    StepInfo,
    check_input,
    check_jacobian,
    check_model,
    check_problem,
    check_tol,
    jacobian_at,
)
from jaxilc._problem import TrackingProblem
from jaxilc._solver import Path
from jaxilc._status import Status


class LawState(NamedTuple):
    """State of a classic law: the input ``u`` ``(N, m_u)``, the last measurement ``p``
    ``(N, m)`` and the steps taken ``k``."""

    u: jax.Array
    p: jax.Array
    k: jax.Array


class _Law(Policy):
    """A law ``u_{k+1} = next_input(u_k, e_k)``; the bookkeeping is shared (the guard
    against a failed measurement is :meth:`Policy.update`'s)."""

    def init(self, u0, y0) -> LawState:
        """State before the first step: ``u = u0``, ``p = y0``."""
        u0, y0 = self.check_start(u0, y0)
        return LawState(u0, y0, jnp.zeros((), jnp.int32))

    @abc.abstractmethod
    def next_input(self, u: jax.Array, e: jax.Array) -> jax.Array:
        """The law: the next input from the input ``u`` and the error ``e`` it left."""

    def input(self, state: LawState) -> jax.Array:
        """The input to apply in the next experiment, ``state.u``."""
        return state.u

    def first_input(self, u0) -> jax.Array:
        """``u0`` itself: the law applies the user's first input as it is."""
        return u0

    def learn(self, state: LawState, y: jax.Array, active) -> tuple[LawState, StepInfo]:
        """One step of the law (pure)."""
        du = self.next_input(state.u, self.problem.target - y) - state.u
        new = LawState(state.u + du, y, state.k + 1)
        info = StepInfo(du, jnp.zeros_like(y), jnp.sqrt(jnp.sum(du**2)), jnp.ones(()), jnp.int32(Status.SOLVED),
                        jnp.zeros((), jnp.int32), jnp.int32(Path.NONE), self.problem.limit_excess(new.u))
        return new, info

    def _weighted_error(self, e: jax.Array) -> jax.Array:
        return e @ self.problem.Qa  # Q e per sample (Qa symmetric)


class _ModelLaw(_Law):
    """A law that learns through a model's derivatives."""

    model: Plant


class GradientILC(_ModelLaw):
    r"""Gradient ILC: :math:`u_{k+1} = u_k + \beta\, F(u_k)^\top Q\, e_k`, the steepest
    descent of :math:`\tfrac12\|e\|_Q^2` through the model.

    On an LTI plant with lifted matrix :math:`G` and :math:`F = G` the error obeys
    :math:`e_{k+1} = (I - \beta\, G G^\top Q)\, e_k`: it decreases monotonically in
    :math:`\|\cdot\|_Q` for :math:`0 < \beta < 2 / \lambda_{max}(G^\top Q G)` and grows
    beyond that.

    Args:
        problem: the :class:`TrackingProblem` (target and ``Qa``; limits are not enforced).
        model: ``u (N, m_u) -> y (N, m)``, the source of :math:`F^\top v`.
        gain: :math:`\beta > 0` (a leaf: sweep it with :func:`jaxilc.study`), in the units
            of :math:`1/\lambda_{max}(F^\top Q F)`: ``alpha / lifted_gain(problem, model, u0)``
            with :math:`0 < \alpha < 2` (:func:`lifted_gain`).
        jacobian: ``None`` (default: :math:`F^\top v` as one reverse-mode product through
            the model, no matrix), a function ``u -> F`` or an ``(N·m, N·m_u)`` array.
        tol: :func:`jaxilc.run` freezes once ``||Δu|| < tol``.
    """

    gain: jax.Array
    jacobian: object

    def __init__(self, problem: TrackingProblem, model: Plant, *, gain, jacobian=None, tol=0.0):
        self.problem = check_problem(problem)
        self.model = check_model(model)
        self.gain = as_array(gain, "gain", ndim=0)
        check_positive(self.gain, "gain")
        self.jacobian = None if jacobian is None else check_jacobian(jacobian, problem)
        self.tol = check_tol(tol)

    def next_input(self, u, e):
        v = self._weighted_error(e)
        if self.jacobian is None:
            _, pullback = jax.vjp(self.model, u)
            (g,) = pullback(v)
        else:
            g = (jacobian_at(self.model, self.jacobian, u).T @ v.ravel()).reshape(u.shape)
        return u + self.gain * g


class NormOptimalILC(_ModelLaw):
    r"""Norm-optimal ILC: the input that minimises the next trial's predicted cost

    .. math::

        u_{k+1} = \arg\min_u\ \|e_k - F (u - u_k)\|_Q^2 + \|u - u_k\|_S^2 + \|u\|_R^2
        = u_k + (F^\top Q F + S + R)^{-1} (F^\top Q e_k - R\, u_k),

    with :math:`F = F(u_k)`, :math:`S = s I`, :math:`R = r I` (Amann, Owens & Rogers 1996;
    the input term is Norrlöf's). On an LTI plant with :math:`F = G` and :math:`r = 0` the
    error obeys :math:`e_{k+1} = (I + G S^{-1} G^\top Q)^{-1} e_k`: it decreases
    monotonically in :math:`\|\cdot\|_Q` for every :math:`s > 0`.

    Args:
        problem: the :class:`TrackingProblem` (target and ``Qa``; limits are not enforced).
        model: ``u (N, m_u) -> y (N, m)``.
        input_change_weight: :math:`s > 0` (a leaf), in the units of
            :math:`\lambda_{max}(F^\top Q F)`: ``sigma * lifted_gain(problem, model, u0)``
            (:func:`lifted_gain` says what ``sigma`` does).
        input_weight: :math:`r \ge 0` (a leaf; default 0).
        jacobian: ``"fwd"`` (default), ``"rev"``, a function ``u -> F`` or an array.
        tol: :func:`jaxilc.run` freezes once ``||Δu|| < tol``.
    """

    input_change_weight: jax.Array
    input_weight: jax.Array
    jacobian: object

    def __init__(self, problem: TrackingProblem, model: Plant, *, input_change_weight, input_weight=0.0,
                 jacobian="fwd", tol=0.0):
        self.problem = check_problem(problem)
        self.model = check_model(model)
        self.input_change_weight = as_array(input_change_weight, "input_change_weight", ndim=0)
        check_positive(self.input_change_weight, "input_change_weight")
        self.input_weight = as_array(input_weight, "input_weight", ndim=0)
        check_nonnegative(self.input_weight, "input_weight")
        self.jacobian = check_jacobian(jacobian, problem)
        self.tol = check_tol(tol)

    def next_input(self, u, e):
        F = jacobian_at(self.model, self.jacobian, u)
        Qa = self.problem.Qa
        QF = (Qa @ F.reshape(self.problem.n_samples, Qa.shape[0], -1)).reshape(F.shape)
        H = F.T @ QF + (self.input_change_weight + self.input_weight) * jnp.eye(u.size)
        rhs = QF.T @ e.ravel() - self.input_weight * u.ravel()
        du = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(H), rhs)
        return u + du.reshape(u.shape)


class HeuristicILC(_Law):
    r"""Heuristic (P/PD-type) ILC with a lead and a zero-phase Q filter:
    :math:`u_{k+1} = \mathcal Q(u_k + \mathcal L e_k)` per axis, with

    .. math::

        (\mathcal L e)(i) = k_p\, e(i + \ell) + k_d\, \frac{e(i + \ell) - e(i + \ell - 1)}{dt}

    (samples beyond the trial count as zero) and :math:`\mathcal Q` a symmetric Gaussian
    kernel (zero phase; non-causal, which is allowed: it filters a whole trial between
    experiments), its magnitude :math:`1/\sqrt2` at ``q_cutoff`` Hz, rows normalised to unit
    DC gain. On an LTI plant with lifted :math:`G` and no Q filter the
    error obeys :math:`e_{k+1} = (I - G L) e_k`: monotone in the 2-norm when
    :math:`\|I - G L\|_2 < 1`, convergent (perhaps after a transient growth) iff the
    spectral radius of :math:`I - G L` is below 1, divergent above 1.

    Args:
        problem: the :class:`TrackingProblem` (target, ``dt``); the law needs as many inputs
            as outputs.
        kp, kd: learning gains, scalars or per axis ``(m,)`` (leaves).
        lead: the lead :math:`\ell \ge 0` in samples (static), typically the plant's delay
            plus one.
        q_cutoff: the Q filter's cutoff in Hz (a leaf), or ``None`` for no Q filter.
        tol: :func:`jaxilc.run` freezes once ``||Δu|| < tol``.
    """

    kp: jax.Array
    kd: jax.Array
    q_cutoff: jax.Array | None
    lead: int = eqx.field(static=True)
    square_law: ClassVar[str] = "a heuristic law"

    def __init__(self, problem: TrackingProblem, *, kp, kd=0.0, lead: int = 1, q_cutoff=None, tol=0.0):
        self.problem = check_problem(problem)
        m = problem.n_outputs
        self.kp, self.kd = (self._gain(g, name, m) for g, name in ((kp, "kp"), (kd, "kd")))
        self.lead = check_int(lead, "lead", 0, problem.n_samples)
        self.q_cutoff = None
        if q_cutoff is not None:
            self.q_cutoff = as_array(q_cutoff, "q_cutoff", ndim=0)
            check_positive(self.q_cutoff, "q_cutoff")
        self.tol = check_tol(tol)

    @staticmethod
    def _gain(g, name, m):
        g = as_array(g, name, ndim=(0, 1))
        if g.ndim and g.shape[0] != m:
            raise ValueError(f"{name} has {g.shape[0]} axes but the target has {m}")
        return g

    def learning(self, e: jax.Array) -> jax.Array:
        r""":math:`\mathcal L e`, ``(N, m)``."""
        N, dt = e.shape[0], self.problem.dt
        ahead = jnp.concatenate([e, jnp.zeros((self.lead + 1, e.shape[1]))])  # e(i), zero past N - 1
        at = ahead[self.lead:self.lead + N]
        before = ahead[self.lead - 1:self.lead - 1 + N] if self.lead else jnp.concatenate(
            [jnp.zeros((1, e.shape[1])), e[:-1]])
        kp, kd = (jnp.reshape(g, (1, -1)) for g in (self.kp, self.kd))
        return kp * at + kd * (at - before) / dt

    def q_filter(self, u: jax.Array) -> jax.Array:
        r""":math:`\mathcal Q u`, ``(N, m)``: the zero-phase Gaussian low-pass (identity without
        a cutoff)."""
        if self.q_cutoff is None:
            return u
        N, dt = u.shape[0], self.problem.dt
        sigma = jnp.sqrt(jnp.log(2.0)) / (2 * jnp.pi * self.q_cutoff * dt)  # in samples
        lags = jnp.arange(N)[:, None] - jnp.arange(N)[None, :]
        W = jnp.exp(-0.5 * (lags / sigma) ** 2)
        return (W / W.sum(axis=1, keepdims=True)) @ u

    def next_input(self, u, e):
        return self.q_filter(u + self.learning(e))

    def learning_response(self, omega: jax.Array) -> jax.Array:
        r""":math:`L(e^{j\omega})` per axis, ``(F, m)`` complex, ``omega`` in rad/sample:
        :math:`k_p z^\ell + k_d (z^\ell - z^{\ell-1}) / dt` at :math:`z = e^{j\omega}`."""
        z = jnp.exp(1j * omega)[:, None]
        kp, kd = (jnp.reshape(g, (1, -1)) for g in (self.kp, self.kd))
        return (kp + kd * (1 - 1 / z) / self.problem.dt) * z**self.lead

    def q_response(self, omega: jax.Array) -> jax.Array:
        r""":math:`Q(e^{j\omega})`, ``(F,)`` real (zero phase): the Gaussian's
        :math:`e^{-\omega^2 \sigma^2 / 2}`, ``σ`` in samples; 1 without a cutoff."""
        if self.q_cutoff is None:
            return jnp.ones_like(omega)
        sigma = jnp.sqrt(jnp.log(2.0)) / (2 * jnp.pi * self.q_cutoff * self.problem.dt)
        return jnp.exp(-0.5 * (omega * sigma) ** 2)


class Convergence(NamedTuple):
    r"""How a policy iterates on an LTI plant :math:`y = G u + c` near ``u``:
    ``T`` :math:`= \partial u_{k+1} / \partial u_k` (the lifted input map, ``(N·m_u, N·m_u)``),
    its ``spectral_radius`` (below 1: the iteration converges, after a transient growth
    perhaps; above 1: it diverges) and its induced 2-``norm`` (below 1: the distance to the
    fixed point shrinks every trial)."""

    T: jax.Array
    spectral_radius: jax.Array
    norm: jax.Array


def lifted_convergence(policy: Policy, G, u=None) -> Convergence:
    r"""The convergence condition of ``policy`` on the lifted plant :math:`y = G u`, checked
    before a run. For a linear law :math:`u_{k+1} = \mathcal Q(u_k + \mathcal L e_k)` the map
    is :math:`T = \mathcal Q (I - \mathcal L G)`, whatever the plant's offset; for
    :class:`GradientILC` :math:`I - \beta G^\top Q G`. It is computed by differentiating one
    ``update`` through the plant at ``u`` (default zeros), so it holds for any policy: for
    SQP-ILC it is the local map where the active set does not change."""
    if not isinstance(policy, Policy):
        raise ValueError(f"policy must be a jaxilc Policy, got {type(policy).__name__}")
    G = as_array(G, "G", ndim=2)
    shape = policy.problem.target.shape
    if G.shape[0] != shape[0] * shape[1] or G.shape[1] % shape[0]:
        raise ValueError(f"G has shape {G.shape} but the problem needs ({shape[0] * shape[1]}, N·m_u)")
    u = jnp.zeros((shape[0], G.shape[1] // shape[0])) if u is None else policy.check_input(u, "u")

    def next_input(flat):
        x = flat.reshape(u.shape)
        y = (G @ flat).reshape(shape)
        new, _ = policy.update(policy.init(x, y), y)
        return policy.input(new).ravel()

    T = jax.jacfwd(next_input)(u.ravel())
    return Convergence(T, jnp.max(jnp.abs(jnp.linalg.eigvals(T))), jnp.linalg.norm(T, 2))


def lifted_gain(problem: TrackingProblem, model: Plant, u, *, jacobian="fwd") -> jax.Array:
    r""":math:`\lambda_{max}(F^\top Q F)`, :math:`F = F(u)` the model's lifted Jacobian at
    ``u`` and :math:`Q = I_N \otimes Q_a`: the squared gain of the weighted model, the scale
    that a classic law's gain or weight is relative to.

    - :class:`GradientILC`: ``gain = alpha / lifted_gain(...)``; on an LTI plant with
      :math:`F = G` the error decreases monotonically for :math:`0 < \alpha < 2` and grows
      for :math:`\alpha > 2`.
    - :class:`NormOptimalILC`: ``input_change_weight = sigma * lifted_gain(...)``; each
      singular direction of the error shrinks by :math:`1/(1 + \lambda_i/s)` a trial,
      the strongest by :math:`1/(1 + 1/\sigma)`; a small :math:`\sigma` trusts the model
      down to directions of relative gain :math:`\sigma`, where a wrong model drives the
      input (``1e-2`` relative is a bold start, ``1`` a cautious one).

    ``jacobian``: as the laws take it (``"fwd"``, ``"rev"``, a function ``u -> F`` or an
    array). Forms ``F`` and the ``(N·m_u)²`` matrix :math:`F^\top Q F`."""
    problem, model = check_problem(problem), check_model(model)
    u = check_input(problem, u, "u", model)
    F = jacobian_at(model, check_jacobian(jacobian, problem), u)
    Qa = problem.Qa
    QF = (Qa @ F.reshape(problem.n_samples, Qa.shape[0], -1)).reshape(F.shape)
    return jnp.linalg.eigvalsh(0.5 * (F.T @ QF + QF.T @ F))[-1]


class ModelFreeState(NamedTuple):
    """State of :class:`ModelFreeILC`: the input ``u``, the measurement ``p`` at ``u``, the
    gradient steps taken ``k``, ``probing`` (the next experiment is the probe ``u + delta``),
    the probe ``delta`` and its scale (``delta = probe · J v / scale``), and the norm of the
    last gradient step."""

    u: jax.Array
    p: jax.Array
    k: jax.Array
    probing: jax.Array
    delta: jax.Array
    scale: jax.Array
    last_norm: jax.Array


class ModelFreeILC(Policy):
    r"""Model-free gradient ILC by time reversal (after Huo, Freeman & Liu): the gradient
    :math:`G^\top Q e_k` of :math:`\tfrac12\|e\|_Q^2` is measured by one extra experiment.

    With :math:`J` the time reversal of a trajectory and :math:`v = Q e_k`, the probe
    :math:`u_k + \delta`, :math:`\delta = a\, J v / \max|v|`, gives
    :math:`y' - y_k = G\delta`, and :math:`J (y' - y_k) \max|v| / a = J G J\, v`, which is
    :math:`G^\top v` for a time-invariant plant whose impulse-response blocks are symmetric
    (single-axis, or decoupled axes; an approximation otherwise, and for a nonlinear plant
    the probe's amplitude :math:`a` sets the linearisation error). Then
    :math:`u_{k+1} = u_k + \beta\, G^\top Q e_k`, as :class:`GradientILC` with
    :math:`F = G`, from two experiments per step.

    Every experiment is one step of :func:`jaxilc.run`: the trial at :math:`u_k` and then the
    probe, so ``K`` run iterations are ``K/2`` gradient steps and every extra experiment is
    counted (``result.u`` holds the probes too). ``StepInfo.du`` is zero on the probe's
    request; ``step_norm`` reports the last gradient step.

    Args:
        problem: the :class:`TrackingProblem` (target, ``Qa``); as many inputs as outputs.
        gain: :math:`\beta > 0` (a leaf).
        probe: the probe's amplitude :math:`a > 0` in input units (a leaf).
        tol: :func:`jaxilc.run` freezes once a gradient step is below ``tol``.
    """

    gain: jax.Array
    probe: jax.Array
    square_law: ClassVar[str] = "a model-free law"

    def __init__(self, problem: TrackingProblem, *, gain, probe, tol=0.0):
        self.problem = check_problem(problem)
        self.gain = as_array(gain, "gain", ndim=0)
        check_positive(self.gain, "gain")
        self.probe = as_array(probe, "probe", ndim=0)
        check_positive(self.probe, "probe")
        self.tol = check_tol(tol)

    def init(self, u0, y0) -> ModelFreeState:
        """State before the first step; the first ``update``, with ``y0`` again (as for every
        policy), sets the first probe."""
        u0, y0 = self.check_start(u0, y0)
        none_yet = jnp.full((), jnp.inf)  # no gradient step yet: never below tol
        return ModelFreeState(u0, y0, jnp.zeros((), jnp.int32), jnp.zeros((), bool), jnp.zeros_like(u0),
                              jnp.ones(()), none_yet)

    def input(self, state: ModelFreeState) -> jax.Array:
        """The input of the next experiment: the probe ``u + δ`` on a probing trial, else ``u``."""
        return jnp.where(state.probing, state.u + state.delta, state.u)

    def first_input(self, u0) -> jax.Array:
        """``u0`` itself."""
        return u0

    def _probe_at(self, y):
        v = (self.problem.target - y) @ self.problem.Qa
        scale = jnp.max(jnp.abs(v))
        safe = jnp.where(scale > 0, scale, 1.0)
        return self.probe * v[::-1] / safe, safe

    def learn(self, state: ModelFreeState, y: jax.Array, active) -> tuple[ModelFreeState, StepInfo]:
        """The probe's measurement makes a gradient step; the trial's measurement sets the
        next probe (pure)."""
        gradient = (y - state.p)[::-1] * state.scale / self.probe  # J (y' - y_k) max|v| / a
        stepped = state.probing
        du = jnp.where(stepped, self.gain * gradient, 0.0)
        delta, scale = self._probe_at(y)
        norm = jnp.sqrt(jnp.sum(du**2))
        new = ModelFreeState(
            u=state.u + du,
            p=jnp.where(stepped, state.p, y),
            k=state.k + stepped.astype(state.k.dtype),
            probing=~stepped,
            delta=jnp.where(stepped, state.delta, delta),
            scale=jnp.where(stepped, state.scale, scale),
            last_norm=jnp.where(stepped, norm, state.last_norm),
        )
        status = jnp.int32(Status.SOLVED)
        # a trial's measurement is no step: report the last gradient step (tol freezes on it)
        step_norm = jnp.where(stepped, norm, state.last_norm)
        info = StepInfo(du, jnp.zeros_like(y), step_norm, jnp.ones(()), status, jnp.zeros((), jnp.int32),
                        jnp.int32(Path.NONE), self.problem.limit_excess(self.input(new)))
        return new, info


class FrequencyCondition(NamedTuple):
    r"""``gain[f]`` :math:`= \bar\sigma\big(Q(e^{j\omega})(I - L(e^{j\omega}) G(e^{j\omega}))\big)`
    at ``frequency_hz[f]``; ``worst`` its maximum: below 1, the trial-to-trial error map
    contracts at every frequency (monotone convergence for long trials)."""

    frequency_hz: jax.Array
    gain: jax.Array
    worst: jax.Array


def frequency_condition(policy: HeuristicILC, G, n_frequencies: int = 512) -> FrequencyCondition:
    r"""The frequency-domain form of :func:`lifted_convergence` for :class:`HeuristicILC`:
    :math:`\sup_\omega \bar\sigma(Q(1 - L G)) < 1`, from the first block column of the
    lifted plant ``G`` (its impulse response, read as time-invariant). For a lead of zero and
    no Q filter the lifted map is a truncated Toeplitz operator of this symbol, so its
    induced norm never exceeds ``worst``; a lead or the Q filter's edges add end effects."""
    if not isinstance(policy, HeuristicILC):
        raise ValueError(f"policy must be a HeuristicILC, got {type(policy).__name__}")
    G = as_array(G, "G", ndim=2)
    N, m = policy.problem.target.shape
    if G.shape != (N * m, N * m):
        raise ValueError(f"G has shape {G.shape} but the problem needs ({N * m}, {N * m})")
    check_int(n_frequencies, "n_frequencies", 2)
    H = G[:, :m].reshape(N, m, m)  # impulse response blocks H_i = G[i m:(i+1) m, :m]
    omega = jnp.linspace(0.0, jnp.pi, n_frequencies)
    Gw = jnp.einsum("fi,iab->fab", jnp.exp(-1j * omega[:, None] * jnp.arange(N)[None, :]), H)
    Lw = policy.learning_response(omega)
    M = policy.q_response(omega)[:, None, None] * (jnp.eye(m)[None] - Lw[:, :, None] * Gw)
    gain = jnp.linalg.svd(M, compute_uv=False)[:, 0]
    return FrequencyCondition(omega / (2 * jnp.pi * policy.problem.dt), gain, jnp.max(gain))
