r"""The SQP-ILC policy (Algorithm 1 of the paper): configuration apart from state.

Each trial ``k`` takes the measurement :math:`y_k = f(u_k) + w_k`, builds the QP (qp-2)

.. math::

    \min_{\Delta u, \Delta p}\ \tfrac12 \Delta u^\top R\, \Delta u + \tfrac12 \Delta p^\top Q\, \Delta p
        + \nabla_u J^\top \Delta u + \nabla_p J^\top \Delta p
    \quad\text{s.t.}\quad \Delta p = F(u_k)\Delta u + (y_k - p_k),\;
    u_k + \Delta u \in \mathcal U,\; p_k + \Delta p \in \mathcal Y

with :math:`F = \nabla f_{model}(u_k)` from JAX, :math:`Q = 2 I\otimes Q_a`,
:math:`R = \nabla^2_u J - \nabla^2_u(\lambda_k^\top f_{model})(u_k)` (the curvature term only
with ``hessian="exact"``, projected onto the PSD cone by eigenvalue clipping), and updates
:math:`z_{k+1} = z_k + \eta_k \Delta z^*`, :math:`(\lambda, \sigma) \leftarrow` the QP's
multipliers, :math:`\eta_k` = ``step_size(k)`` for ``k = 1, 2, …``.

Failure policy: if the measurement has NaN/inf or the QP does not solve (infeasible,
iteration limit, solver error), the step is rejected and the state is returned unchanged
(``k`` too), with the reason in ``StepInfo.status``. The next trial then repeats the same
input, so a transient failure costs one experiment and never a bad step.
"""

from __future__ import annotations

import abc
import warnings
from collections.abc import Callable
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxilc import _linalg, _trees, _window
from jaxilc._checks import (
    as_array,
    as_trajectory,
    check_float64,
    check_int,
    check_nonnegative,
    check_shape,
    is_concrete,
)
from jaxilc._problem import TrackingProblem
from jaxilc._qp import (
    QP,
    QPSolution,
    Step,
    build_condensed,
    build_full,
    limit_rows,
    step_from_condensed,
    step_from_full,
)
from jaxilc._robust import Uncertainty, robust_output_rows
from jaxilc._schedules import Schedule, as_schedule, power_decay
from jaxilc._solver import Bands, QPSolver, as_solver, solve_qp, solve_qp_from
from jaxilc._status import Status

Plant = Callable[[jax.Array], jax.Array]


class KeptQP(NamedTuple):
    r"""What a constant Jacobian fixes for a whole run: ``F`` and the condensed Hessian
    :math:`P = R + F^\top Q F`. The rows ``C`` are fixed too, but are built in each step
    instead of kept: the solvers inside XLA read the difference rows only through
    :class:`~jaxilc.qp.Bands` and the workspace rows from their own set-up, so the dense
    copy is never formed (at N = 5000, 2 axes, it would hold 3.2 GB)."""

    F: jax.Array
    P: jax.Array


class ILCState(NamedTuple):
    """Policy state: ``u`` ``(N, m_u)``, ``p`` ``(N, m)``, multipliers, steps taken ``k``;
    ``kept`` is the QP data a constant Jacobian fixes (``None`` when it changes), and
    ``solver`` the QP backend's own state (:meth:`QPSolver.init`: for the solvers inside
    XLA a factorisation kept for the run and the last active set; opaque to the policy)."""

    u: jax.Array
    p: jax.Array
    lam: jax.Array
    sigma: jax.Array
    k: jax.Array
    kept: KeptQP | None = None
    solver: object = None


class StepInfo(NamedTuple):
    """What one step did: the QP step, its norm ``||Δz*||``, ``η``, status, solver
    iterations (active-set changes plus interior-point iterations; 0 when the hot start is
    already optimal, e.g. no limit active), the :class:`~jaxilc.Path` that solved the QP
    (``Path.NONE`` for the laws that solve none) and the next input's
    :meth:`~jaxilc.TrackingProblem.limit_excess` (0 when it meets every v/a/j limit)."""

    du: jax.Array
    dp: jax.Array
    step_norm: jax.Array
    eta: jax.Array
    status: jax.Array
    qp_iterations: jax.Array
    qp_path: jax.Array
    limit_excess: jax.Array


def model_jacobian(model: Plant, u: jax.Array, mode: str = "fwd", window: int | None = None) -> jax.Array:
    """:math:`F = \\partial\\, \\mathrm{vec}\\, f(u) / \\partial\\, \\mathrm{vec}\\, u`, shape ``(N·m, N·m_u)``.
    With ``window`` (the model's output at sample ``t`` depends on its inputs at samples
    ``t - window + 1 … t`` only) from ``window·m_u`` compressed JVPs (``"fwd"``) or
    ``window·m`` VJPs (``"rev"``) instead of ``N·m_u`` or ``N·m`` (see :mod:`jaxilc._window`)."""
    if window is not None:
        return _window.jacobian(model, u, mode, check_int(window, "window"))
    jac = {"fwd": jax.jacfwd, "rev": jax.jacrev}[mode](model)(u)
    n_out = jac.size // u.size
    return jac.reshape(n_out, u.size)


def check_jacobian(jacobian, problem: TrackingProblem):
    """``jacobian`` as a policy holds it: ``"fwd"``, ``"rev"``, a function ``u -> F`` or an
    ``(N·m, N·m_u)`` array (a constant Jacobian)."""
    if callable(jacobian) or (isinstance(jacobian, str) and jacobian in ("fwd", "rev")):
        return jacobian
    if isinstance(jacobian, str):
        raise ValueError(f"jacobian must be 'fwd', 'rev', a function or an array, got {jacobian!r}")
    jacobian = as_array(jacobian, "jacobian", ndim=2)
    N, m = problem.n_samples, problem.n_outputs
    if jacobian.shape[0] != N * m or jacobian.shape[1] % N:
        raise ValueError(f"jacobian has shape {jacobian.shape} but the problem needs ({N * m}, N·m_u)")
    return jacobian


def jacobian_at(model: Plant, jacobian, u: jax.Array, window: int | None = None) -> jax.Array:
    """:math:`F(u)` from a :func:`check_jacobian` value: a mode of :func:`model_jacobian`, a
    function of ``u`` or a constant array."""
    if isinstance(jacobian, str):
        return model_jacobian(model, u, jacobian, window)
    return jacobian(u) if callable(jacobian) else jacobian


def psd_clip(M: jax.Array) -> jax.Array:
    """Nearest PSD matrix in Frobenius norm: eigenvalues below zero set to zero."""
    M = 0.5 * (M + M.T)
    w, V = _linalg.eigh(M)
    return (V * jnp.maximum(w, 0.0)[None, :]) @ V.T


def check_problem(problem) -> TrackingProblem:
    if not isinstance(problem, TrackingProblem):
        raise ValueError(f"problem must be a TrackingProblem, got {type(problem).__name__}")
    return problem


def check_model(model) -> Plant:
    if not callable(model):
        raise ValueError("model must be a function u (N, m_u) -> y (N, m)")
    return model


def check_tol(tol) -> jax.Array:
    tol = as_array(tol, "tol", ndim=0)
    check_nonnegative(tol, "tol")
    return tol


def check_input(problem: TrackingProblem, u, name: str = "u0", model: Plant | None = None,
                square_law: str | None = None, window: int | None = None, jacobian="fwd") -> jax.Array:
    """``u`` as float64 after checking its shape against ``problem`` (samples, input axes),
    against ``model``'s output where one is given, for a ``square_law`` (its name, for
    the error) against the outputs, and with a ``window`` and a ``"fwd"``/``"rev"``
    ``jacobian`` the model's compressed Jacobian at ``u`` where ``u`` is concrete
    (:func:`jaxilc._window.check_compressed`)."""
    u = as_trajectory(u, name)
    N = problem.n_samples
    if u.shape[0] != N:
        hint = f": is it transposed? pass {name}.T" if u.shape[1] == N else ""
        raise ValueError(f"{name} has {u.shape[0]} samples (rows) but the target has {N}{hint}")
    m_u = problem.n_inputs
    if m_u is not None and u.shape[1] != m_u:
        raise ValueError(f"{name} has {u.shape[1]} axes but Ra/limits are given for {m_u}")
    if square_law is not None:
        check_shape(u.shape, problem.target.shape, name, f"{square_law} (as many inputs as outputs)")
    if model is not None:
        check_shape(jax.eval_shape(model, u).shape, problem.target.shape, "model output", "the target")
    if window is not None and isinstance(jacobian, str) and is_concrete(u):
        _window.check_compressed(model, u, jacobian, window)
    return u


class Policy(eqx.Module):
    r"""What every ILC policy offers :func:`jaxilc.run` and :func:`jaxilc.study`.

    A policy is an ``equinox.Module``: a pytree whose numeric parameters (step-size
    schedule, weights, learning gains, tolerances) are leaves and whose structure (model,
    solver, formulation) is static, so ``jax.vmap`` over a parameter or ``jax.grad`` with
    respect to it reaches it through the policy itself, and a policy with new numbers but
    the same structure reuses every compilation. It holds configuration only; its state
    is a pytree of its own, passed explicitly:

    - ``init(u0, y0) -> state``: the state before the first step (``y0`` measured at ``u0``);
    - ``update(state, y, active=True) -> (state, StepInfo)``: pure; the update from the
      measurement ``y`` of ``input(state)``. Where ``active`` is False (a converged member of
      a batch) the policy may skip its work: :func:`jaxilc.run` discards that result. A
      measurement with NaN or inf (a failed experiment) leaves every bit of the state as it
      was and reports ``Status.BAD_MEASUREMENT`` with a zero step: one guard for every
      policy, around its own ``learn`` (as ``optax.apply_if_finite`` wraps a
      transformation);
    - ``learn(state, y, active) -> (state, StepInfo)``: the policy's own update from a
      finite measurement (what a new policy implements, with ``init``);
    - ``input(state)``: the input of the next experiment;
    - ``step(state, y)``: ``update``, jitted, for one experiment at a time on a machine.

    ``problem`` is the :class:`TrackingProblem` (target, weights, limits); ``run`` freezes a
    run once a step solved with ``step_norm < tol``.
    """

    problem: TrackingProblem
    tol: jax.Array
    #: a law that needs as many input axes as outputs names itself here (for the error)
    square_law: ClassVar[str | None] = None

    @abc.abstractmethod
    def init(self, u0: jax.Array, y0: jax.Array) -> object:
        """State before the first step, from the first input ``u0`` and its measurement ``y0``."""

    @abc.abstractmethod
    def learn(self, state, y: jax.Array, active) -> tuple[object, StepInfo]:
        """``(state, StepInfo)`` after the finite measurement ``y`` of ``input(state)``."""

    def update(self, state, y: jax.Array, active=True) -> tuple[object, StepInfo]:
        """``(state, StepInfo)`` after the measurement ``y`` of ``input(state)`` (pure); a
        measurement with NaN or inf leaves the state as it was (``Status.BAD_MEASUREMENT``)."""
        measured = jnp.all(jnp.isfinite(y))
        new, info = self.learn(state, jnp.where(measured, y, 0.0), active & measured)
        keep = lambda a, b: a if a is b else jnp.where(measured, a, b)  # a leaf passed through stays itself
        return jax.tree.map(keep, new, state), info._replace(
            du=keep(info.du, 0.0), dp=keep(info.dp, 0.0), step_norm=keep(info.step_norm, 0.0),
            status=keep(info.status, jnp.int32(Status.BAD_MEASUREMENT)),
            limit_excess=keep(info.limit_excess, self.problem.limit_excess(self.input(state))))

    @abc.abstractmethod
    def input(self, state) -> jax.Array:
        """The input to apply in the next experiment."""

    @abc.abstractmethod
    def first_input(self, u0) -> jax.Array:
        """The input to apply in the first experiment, from the user's ``u0``
        (:func:`jaxilc.run` applies it)."""

    def check_input(self, u, name: str = "u0") -> jax.Array:
        """``u`` as float64 after checking its shape against the problem, against the
        policy's ``model`` where it has one, and against the outputs for a
        :attr:`square_law` (:func:`check_input`)."""
        return check_input(self.problem, u, name, getattr(self, "model", None), self.square_law,
                           getattr(self, "window", None), getattr(self, "jacobian", "fwd"))

    def check_start(self, u0, y0) -> tuple[jax.Array, jax.Array]:
        """``(u0, y0)`` for :meth:`init`, checked against the problem."""
        u0 = self.check_input(u0)
        y0 = as_trajectory(y0, "y0")
        check_shape(y0.shape, self.problem.target.shape, "y0", "the target")
        return u0, y0

    def step(self, state, y) -> tuple[object, StepInfo]:
        """One update from measurement ``y`` of ``input(state)`` (jitted)."""
        changed, info = _update_jit(self, state, self._check_measurement(y, state))
        return _trees.restore(changed, state), info

    def _check_measurement(self, y, state) -> jax.Array:
        if state is None or not hasattr(state, "u"):
            raise ValueError(f"state must be the policy's state, got {type(state).__name__}: start with "
                             "state = policy.init(u0, y0)")
        check_float64()
        y = jnp.asarray(y, jnp.float64)
        check_shape(y.shape, self.problem.target.shape, "y", "the target")
        return y


@eqx.filter_jit
def _update_jit(policy, state, y):
    # the leaves the update passes through (a kept QP set-up) go in but not out: returning
    # them would copy them every step
    new, info = policy.update(state, y)
    return _trees.changed(new, state), info


class SQPILC(Policy):
    r"""SQP-based ILC policy. Holds configuration only; the state is an :class:`ILCState`.

    Args:
        problem: the :class:`TrackingProblem`.
        model: pure JAX function ``u (N, m_u) -> y (N, m)`` supplying derivatives.
        step_size: a schedule ``k -> η_k`` (``k = 1, 2, …``) or a constant float.
        hessian: ``"zero"`` (the paper's models) or ``"exact"``
            (:math:`\nabla^2_u(\lambda^\top f_{model})` through JAX, PSD-projected).
        formulation: ``"condensed"`` (default; Δp eliminated, faster) or ``"full"``
            (the paper's variables ``(Δu, Δp)``).
        solver: a :class:`QPSolver` or a backend name. Default: ``"auto"`` (inside XLA:
            the hot-started active-set method where the active set moves little, an
            interior-point crash start finished by the active-set method where it moves a
            lot; exact to round-off; it needs the condensed Hessian
            :math:`F^\top Q F + R` to be positive definite, which holds when the
            model's Jacobian has full column rank on the null space of :math:`R`, and
            reports ``Status.SOLVER_ERROR`` otherwise) for the condensed form,
            ``"proxsuite"`` (the reference) for the full form, whose ``diag(R, Q)`` is
            singular; any other backend by name (``"proxqp"``, ``"clarabel"``, …).
        tol: :func:`jaxilc.run` freezes a run once ``||Δz*|| < tol`` (0: never).
        jacobian: ``"fwd"`` (``jax.jacfwd``), ``"rev"`` (``jax.jacrev``), a function
            ``u -> F``, or an ``(N·m, N·m_u)`` array (a constant Jacobian).
        constant_jacobian: the model is affine in ``u`` (a lifted linear model): its
            Jacobian is evaluated once, at the first input, and the QP's Hessian, rows and
            factorisation are set up once per run (:class:`KeptQP` in the state) instead
            of once per QP. Implied by an array ``jacobian``.
        feasible_start: apply ``u0`` projected onto the v/a/j limits
            (:meth:`first_input`, default True). The QP keeps :math:`u_k + \Delta u` within
            the limits, so with :math:`\eta_k \le 1` every input
            :math:`u_{k+1} = (1 - \eta_k) u_k + \eta_k (u_k + \Delta u)` meets them once the
            first one does; an infeasible ``u0`` would otherwise leave every input of a run
            with :math:`\eta_0 < 1` outside them (approaching them geometrically). False:
            ``u0`` is applied as given. ``StepInfo.limit_excess`` and
            ``ILCResult.limit_excess`` say how far any applied input is over a limit.
        window: the model's output at sample ``t`` depends on its inputs at samples
            ``t - window + 1 … t`` only (a causal model with a finite memory: a
            :class:`jaxilc.models.WindowedMLP` with that window, an FIR model). Its Jacobian
            is then banded, and the policy uses it: ``"fwd"``/``"rev"`` take ``window·m_u``
            JVPs (``window·m`` VJPs) instead of ``N·m_u`` (``N·m``), and the condensed
            Hessian's :math:`F^\top Q F` is formed by blocks in :math:`O(N\,\mathrm{window}^2)`
            instead of :math:`O(N^3)` where that is cheaper (:mod:`jaxilc._window`). The
            same QP, to round-off. With ``"fwd"``/``"rev"`` the start is checked (by
            :func:`jaxilc.run`, :func:`jaxilc.study` and :meth:`init`, where ``u0`` is
            concrete): one random JVP of the model must agree with the compressed Jacobian,
            else it raises. A constant ``jacobian`` array must be zero outside the window
            (checked here); a ``jacobian`` function is taken as it is (the product reads
            only its band). Condensed form only.
        uncertainty: an :class:`~jaxilc.Uncertainty`: robust output constraints. The
            workspace then holds for the next *measured* output of every machine in that
            set, on the applied step :math:`\eta_k\Delta u` (a block of rows for each
            vertex :math:`G_v` of the set, with a margin that scales with the step's size
            on a trust region: see :mod:`jaxilc._robust` and the page "Constraints that
            hold on the machine") in place of the nominal
            :math:`y_k + F\Delta u \in \mathcal W`. Where only the zero step meets them the
            step is rejected with ``Status.ROBUST_INFEASIBLE``. Condensed form only.

    One experiment at a time::

        policy = SQPILC(problem, model)
        y0 = experiment(u0)
        state = policy.init(u0, y0)
        y = y0
        for _ in range(10):
            state, info = policy.step(state, y)
            y = experiment(policy.input(state))

    ``step_size.c`` and ``step_size.eta0`` (a :func:`power_decay`), ``tol`` and the
    problem's weights are leaves: ``jaxilc.study(..., over=(lambda p: p.step_size.c, cs))``
    sweeps one in the same vmap as the noise realizations.
    """

    model: Plant
    step_size: Schedule
    jacobian: object
    hessian: str = eqx.field(static=True)
    formulation: str = eqx.field(static=True)
    solver: QPSolver = eqx.field(static=True)
    constant_jacobian: bool = eqx.field(static=True)
    feasible_start: bool = eqx.field(static=True)
    window: int | None = eqx.field(static=True)
    uncertainty: Uncertainty | None = None

    def __init__(
        self,
        problem: TrackingProblem,
        model: Plant,
        *,
        step_size=None,
        hessian: str = "zero",
        formulation: str = "condensed",
        solver=None,
        tol: float = 0.0,
        jacobian="fwd",
        constant_jacobian: bool = False,
        feasible_start: bool = True,
        window: int | None = None,
        uncertainty: Uncertainty | None = None,
    ):
        check_problem(problem)
        check_model(model)
        if hessian not in ("zero", "exact"):
            raise ValueError(f"hessian must be 'zero' or 'exact', got {hessian!r}")
        if formulation not in ("condensed", "full"):
            raise ValueError(f"formulation must be 'condensed' or 'full', got {formulation!r}")
        for name, flag in (("constant_jacobian", constant_jacobian), ("feasible_start", feasible_start)):
            if not isinstance(flag, bool):
                raise ValueError(f"{name} must be a bool, got {flag!r}")
        jacobian = check_jacobian(jacobian, problem)
        constant_jacobian = constant_jacobian or eqx.is_array(jacobian)
        if constant_jacobian and hessian == "exact":
            raise ValueError(
                "hessian='exact' with a constant Jacobian: an affine model has no curvature; "
                "use hessian='zero'"
            )
        if solver is None:
            solver = QPSolver("auto" if formulation == "condensed" else "proxsuite")
        solver = _check_solver(as_solver(solver), formulation)
        self.problem = problem
        self.model = model
        self.step_size = as_schedule(power_decay(1.0, 0.5) if step_size is None else step_size)
        self.hessian = hessian
        self.formulation = formulation
        self.solver = solver
        self.tol = check_tol(tol)
        self.jacobian = jacobian
        self.constant_jacobian = constant_jacobian
        self.feasible_start = feasible_start
        if window is not None:
            window = check_int(window, "window")
            if formulation != "condensed":
                raise ValueError("window needs formulation='condensed': it speeds up the condensed Hessian's "
                                 "F^T Q F, which the full form does not form")
            if eqx.is_array(jacobian):
                _window.check(jacobian, problem.n_samples, window)
        self.window = window
        if uncertainty is not None:
            if not isinstance(uncertainty, Uncertainty):
                raise ValueError(f"uncertainty must be a jaxilc.Uncertainty, got {type(uncertainty).__name__}")
            if formulation != "condensed":
                raise ValueError("uncertainty needs formulation='condensed' (its rows act on Δu)")
            uncertainty.check(problem)
        self.uncertainty = uncertainty

    def _n_rows(self, m_u: int) -> int:
        N = self.problem.n_samples
        rows = sum((N - order) * m_u for order, _ in self.problem.limits())
        if self.problem.workspace is None:
            return rows
        if self.uncertainty is None:
            return rows + N * self.problem.n_outputs
        return rows + self.uncertainty.n_rows(N, self.problem.n_outputs, N * m_u)

    @property
    def _output_blocks(self) -> int:
        """Blocks of output rows in the QP: one (the workspace), or the robust rows' blocks."""
        return 1 if self.uncertainty is None else self.uncertainty.output_blocks

    @property
    def _n_extra(self) -> int:
        """Variables of the condensed QP after ``Δu`` (the robust step's scale)."""
        return 0 if self.uncertainty is None else self.uncertainty.n_extra

    # -- policy ----------------------------------------------------------------------------
    def input(self, state: ILCState) -> jax.Array:
        """The input to apply in the next experiment, ``state.u``."""
        return state.u

    def first_input(self, u0) -> jax.Array:
        r"""The first input to apply: with ``feasible_start`` (default) the input nearest
        ``u0`` that meets the v/a/j limits, :math:`\arg\min_u \|u - u_0\|_2` over them
        (``u0`` itself when it meets them), else ``u0``. On a machine, apply it, measure
        ``y0`` and call :meth:`init` with it. Its derivative in ``u0`` comes from the QP's
        KKT conditions on the rows with a nonzero multiplier: where the projection is
        degenerate (a row at its limit with a zero multiplier) the inside-XLA solvers'
        derivative can miss that row (a host backend's interior multipliers keep it)."""
        if not self.feasible_start or not self.problem.limits():
            return u0
        return project_onto_limits(self.problem, u0)

    def init(self, u0, y0) -> ILCState:
        """State before the first step: ``u = u0``, ``p = y0`` (the first measurement).
        Warns when ``u0`` breaks a limit and ``feasible_start`` is on: apply
        :meth:`first_input` first, or the limits are not kept from the first step on."""
        u0, y0 = self.check_start(u0, y0)
        if self.uncertainty is not None and is_concrete((y0, self.uncertainty)):
            self._warn_near_boundary(y0)
        if self.feasible_start and is_concrete(u0):
            excess = float(self.problem.limit_excess(u0))
            if excess > 1e-6:
                warnings.warn(f"u0 is {excess:.3g} (relative) over a v/a/j limit: apply "
                              "policy.first_input(u0) before the first experiment so that every input "
                              "meets the limits", stacklevel=2)
        kept, qp = self._keep(u0) if self.constant_jacobian else (None, None)
        return ILCState(
            u=u0,
            p=y0,
            lam=jnp.zeros(y0.size),
            sigma=jnp.zeros(self._n_rows(u0.shape[1])),
            k=jnp.zeros((), jnp.int32),
            kept=kept,
            solver=self.solver.init(qp, self._bands(u0.shape[1]) if qp is not None else None),
        )

    def _warn_near_boundary(self, y0):
        N, m = self.problem.target.shape
        nu = jnp.broadcast_to(self.uncertainty.noise, (N, m))
        lower, upper = (jnp.broadcast_to(b, (N, m)) for b in self.problem.workspace)
        if bool(jnp.any((y0 < lower + 2 * nu) | (y0 > upper - 2 * nu))):
            warnings.warn("y0 is within twice the noise bound of the workspace's edge: the robust guarantee "
                          "assumes the machine's output at u0 is the noise bound inside, and it may not be (a "
                          "later measurement may then be outside)", stacklevel=3)

    def _jacobian_at(self, u: jax.Array) -> jax.Array:
        return jacobian_at(self.model, self.jacobian, u, self.window)

    def _keep(self, u0: jax.Array) -> tuple[KeptQP, QP | None]:
        """What a constant Jacobian fixes, and a condensed QP with its ``P`` and rows (for
        the solver's state; ``None`` for the full form)."""
        F = self._jacobian_at(u0)
        R, _ = self.problem.cost_hessian(u0.shape[1])
        if self.formulation == "full":
            return KeptQP(F, None), None
        qp = build_condensed(self.problem, u0, self.problem.target, self.problem.target, F, R,
                             self._output_rows(F, self.problem.target, 1.0), self.window)
        return KeptQP(F, qp.P), qp

    def _bands(self, m_u: int) -> Bands:
        """The condensed QP's leading rows: the v/a/j difference operators."""
        return Bands(tuple(order for order, _ in self.problem.limits()), m_u, self.problem.dt,
                     step_scale=self._n_extra > 0)

    def _hessian_u(self, u: jax.Array, lam: jax.Array) -> jax.Array:
        R, _ = self.problem.cost_hessian(u.shape[1])
        if self.hessian == "zero":
            return R
        shape = u.shape

        def weighted(uf):
            return jnp.vdot(lam, self.model(uf.reshape(shape)).ravel())

        return psd_clip(R - jax.hessian(weighted)(u.ravel()))

    def _warm(self, state: ILCState, n_u: int) -> QPSolution:
        n_lim = self._n_rows(state.u.shape[1]) - (0 if self.problem.workspace is None else state.p.size)
        if self.formulation == "condensed":
            n_x = n_u + self._n_extra
            return QPSolution(jnp.zeros(n_x), jnp.zeros(0), state.sigma, jnp.zeros(n_x))
        z_box = jnp.zeros(n_u + state.p.size)
        if self.problem.workspace is not None:
            z_box = z_box.at[n_u:].set(state.sigma[n_lim:])
        return QPSolution(jnp.zeros(n_u + state.p.size), state.lam, state.sigma[:n_lim], z_box)

    def build_subproblem(self, state: ILCState, y: jax.Array):
        """The QP (qp-2) at ``state`` for measurement ``y`` and the Jacobian it used; with a
        kept setup only ``q`` and the bounds are new."""
        u, p = state.u, state.p
        kept = state.kept
        F = self._jacobian_at(u) if kept is None else kept.F
        R = self._hessian_u(u, state.lam)
        if self.formulation == "condensed":
            eta = jnp.asarray(self.step_size(state.k + 1), jnp.float64)
            qp = build_condensed(self.problem, u, p, y, F, R, self._output_rows(F, y, eta), self.window)
        else:
            qp = build_full(self.problem, u, p, y, F, R)
        if kept is not None and self.formulation == "condensed":
            qp = qp._replace(P=kept.P)  # the builder's own P is dead code
        return qp, F

    def _output_rows(self, F, y, eta):
        if self.uncertainty is None:
            return None
        return robust_output_rows(self.problem, self.uncertainty, F, y, eta)

    def solve_subproblem(
        self, state: ILCState, y: jax.Array, solver=None, active=None
    ) -> tuple[Step, jax.Array, jax.Array]:
        """The QP step ``(Δu, Δp, λ*, σ*)`` at ``state`` for measurement ``y``, with status
        and solver iterations; ``solver`` overrides the policy's (e.g. to compare backends;
        it solves from a fresh state of its own); where ``active`` is False no QP is solved
        (a converged member of a batch)."""
        step, status, iters, _, _ = self._solve_subproblem(state, y, solver, active)
        return step, status, iters

    def _solve_subproblem(self, state, y, solver=None, active=None):
        solver = self.solver if solver is None else _check_solver(as_solver(solver), self.formulation)
        own = solver == self.solver  # the state's solver part is the policy's own backend's
        u, p = state.u, state.p
        qp, F = self.build_subproblem(state, y)
        bands = None if solver.scaling else self._bands(u.shape[1])  # they describe the unscaled QP
        sol, status, iters, solver_state, path = solve_qp_from(
            qp, solver, self._warm(state, u.size), state=state.solver if own else None, bands=bands, active=active)
        solver_state = solver_state if own else state.solver
        if self.formulation == "condensed":
            step = step_from_condensed(self.problem, sol, u, p, y, F, self._output_blocks)
            if self.uncertainty is not None:
                status = jnp.where(status == Status.PRIMAL_INFEASIBLE, jnp.int32(Status.ROBUST_INFEASIBLE), status)
        else:
            step = step_from_full(self.problem, sol, u.size)
        return step, status, iters, solver_state, path

    def learn(self, state: ILCState, y: jax.Array, active) -> tuple[ILCState, StepInfo]:
        """One SQP-ILC update (pure); a rejected step leaves the state as it was."""
        step, status, iters, solver_state, path = self._solve_subproblem(state, y, active=active)
        ok = status == Status.SOLVED
        keep = lambda a, b: a if a is b else jnp.where(ok, a, b)  # a leaf passed through stays itself
        du, dp = keep(step.du, 0.0), keep(step.dp, 0.0)
        eta = jnp.asarray(self.step_size(state.k + 1), jnp.float64)
        state = ILCState(
            u=state.u + eta * du,
            p=state.p + eta * dp,
            lam=keep(step.lam, state.lam),
            sigma=keep(step.sigma, state.sigma),
            k=state.k + ok.astype(state.k.dtype),
            kept=state.kept,
            solver=jax.tree.map(keep, solver_state, state.solver),
        )
        norm = jnp.sqrt(jnp.sum(du**2) + jnp.sum(dp**2))
        return state, StepInfo(du, dp, norm, eta, status, iters, path, self.problem.limit_excess(state.u))


def _check_solver(solver: QPSolver, formulation: str) -> QPSolver:
    if solver.in_xla and formulation == "full":
        raise ValueError(
            f"solver {solver.backend!r} needs a positive definite Hessian, and the full "
            "form's diag(R, Q) is singular: use formulation='condensed' or a host backend "
            "such as 'proxsuite'"
        )
    return solver


def project_onto_limits(problem: TrackingProblem, u: jax.Array) -> jax.Array:
    r""":math:`\arg\min_v \|v - u\|_2` subject to the v/a/j limits of ``problem`` (a QP over
    :math:`\Delta = v - u` with the limits' banded rows, solved inside XLA); ``u`` where the
    solve fails."""
    n = u.size
    G, lo, hi = limit_rows(problem, u)
    free = jnp.full(n, jnp.inf, u.dtype)
    qp = QP(jnp.eye(n, dtype=u.dtype), jnp.zeros(n, u.dtype), jnp.zeros((0, n), u.dtype), jnp.zeros(0, u.dtype),
            G, lo, hi, -free, free)
    bands = Bands(tuple(order for order, _ in problem.limits()), u.shape[1], problem.dt)
    # one active-set loop with a slot for every row (the projection runs once a run: the
    # hot path's two loops and interior-point start would cost more to compile than they save)
    sol, status, _ = solve_qp(qp, QPSolver("active_set", max_active=n), bands=bands)
    return u + jnp.where(status == Status.SOLVED, sol.x.reshape(u.shape), 0.0)
