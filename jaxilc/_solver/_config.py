"""The QP solve's settings, :class:`QPSolver`, and the one registry of backends."""

from __future__ import annotations

import dataclasses
from typing import Any

from jaxilc._checks import check_int
from jaxilc._solver import _proxsuite, _qpsolvers
from jaxilc._solver._backend import Backend
from jaxilc._solver._host import HostBackend
from jaxilc._solver._inside import InsideXLA

_INSIDE = InsideXLA()
BACKENDS: dict[str, Backend] = {"auto": _INSIDE, "active_set": _INSIDE, "interior_point": _INSIDE,
                                "proxsuite": HostBackend(_proxsuite)}
_QPSOLVERS = HostBackend(_qpsolvers)


def backend_named(name: str) -> Backend:
    """The :class:`Backend` called ``name``: one of :data:`BACKENDS`, or any solver that
    qpsolvers finds installed."""
    if name in BACKENDS:
        return BACKENDS[name]
    import qpsolvers

    if name not in qpsolvers.available_solvers:
        raise ValueError(
            f"solver backend {name!r} is not available; choose one of {list(BACKENDS)} or of qpsolvers' "
            f"{sorted(qpsolvers.available_solvers)}"
        )
    return _QPSOLVERS


@dataclasses.dataclass(frozen=True)
class QPSolver:
    """Settings of the QP solve (hashable; static under jit).

    Args:
        backend: ``"proxsuite"`` (default here) for ProxSuite's own dense API (the reference:
            warm start, native two-sided rows and box, ``solve_in_parallel`` for batches);
            one of the solvers inside XLA, exact to round-off and needing a positive
            definite Hessian: ``"active_set"`` (the dual active-set method, hot-started
            from the previous QP), ``"interior_point"`` (an interior-point crash start
            that finds the active set, then the active-set method from it) or ``"auto"``
            (the policy's default for the condensed form: the active-set method where the
            last QP's active set moved by at most ``switch`` rows, else the interior-point
            path; an active-set solve that overruns ``2·switch`` iterations or its slots is
            handed to the interior-point path); or any qpsolvers backend name
            (``"proxqp"``, ``"clarabel"``, ``"osqp"``, ...) for comparison.
        eps_abs, eps_rel: stopping tolerances. For ProxSuite and qpsolvers backends: on the
            residuals of the (scaled) problem, default ``eps_abs = 1e-12`` (the accuracy
            the step needs: docs/benchmarks.md, "Why the solver defaults").
            For ``"active_set"``: a row counts as violated beyond
            ``eps_abs·(‖x‖ + |bound|)`` on unit-norm rows, default 1e-11; ``eps_rel`` unused.
        max_iter: iteration limit; reaching it is reported as ``QPStatus.MAX_ITER``.
        warm_start: start from the previous iteration's multipliers. For ``"active_set"``
            (default on) the previous active set is the starting guess, pruned to a dual
            feasible one: the answer does not depend on it. For ProxSuite (default off;
            single box-free QPs only) it saves iterations but costs accuracy.
        scaling: Ruiz-equilibrate the QP in JAX before the solve (:func:`ruiz_equilibrate`,
            in :func:`solve_qp` itself; the solution is mapped back exactly). Bands and a
            kept set-up describe the QP as given, so they need it off (with it on,
            :meth:`init` keeps none).
            Default: on for the host backends (first-order and interior methods need it),
            off for ``"active_set"``, which normalises its rows itself and whose linear
            algebra does not depend on the column scaling.
        proxsuite_preconditioner: let ProxSuite run its own Ruiz preconditioner too. Off
            by default when ``scaling`` is on: the problem is already equilibrated, and
            ProxSuite's own pass costs more than the solve.
        max_active: solvers inside XLA: slots of the hot-started active-set solve (default
            ``max(128, n/4)``, at most ``n``). By default a QP with more active rows is
            solved again on the interior-point path, with a slot for every row that can
            be active; with ``max_active`` given, it is reported as ``QPStatus.SOLVER_ERROR``.
        switch: ``"auto"`` only: how many rows may have entered or left the last QP's
            active set for the next QP to start on the active-set path (default
            ``max(16, n/8)``: where more move, an interior-point solve costs less than one
            active-set iteration per move).
        num_threads: threads for a batched ProxSuite solve (default: every core; XLA is
            idle while the callback runs).
        options: extra keyword arguments for a qpsolvers backend.
    """

    backend: str = "proxsuite"
    eps_abs: float | None = None
    eps_rel: float = 0.0
    max_iter: int = 10_000
    warm_start: bool | None = None
    scaling: bool | None = None
    proxsuite_preconditioner: bool | None = None
    max_active: int | None = None
    switch: int | None = None
    num_threads: int | None = None
    options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self):
        xla = backend_named(self.backend).in_xla
        if self.scaling is None:
            object.__setattr__(self, "scaling", not xla)
        if self.warm_start is None:
            object.__setattr__(self, "warm_start", xla)
        if self.proxsuite_preconditioner is None:
            object.__setattr__(self, "proxsuite_preconditioner", not self.scaling)
        eps = self.tolerance
        if not (eps >= 0 and self.eps_rel >= 0 and eps + self.eps_rel > 0):
            raise ValueError("solver eps_abs/eps_rel must be non-negative and not both zero")
        if self.max_active is not None:
            check_int(self.max_active, "solver max_active")
        if self.switch is not None:
            check_int(self.switch, "solver switch", minimum=0)
        if isinstance(self.max_iter, bool) or int(self.max_iter) < 1:
            raise ValueError(f"solver max_iter must be a positive int, got {self.max_iter}")

    @property
    def tolerance(self) -> float:
        """``eps_abs``, or the backend's default when it was not given."""
        if self.eps_abs is not None:
            return self.eps_abs
        return 1e-11 if self.in_xla else 1e-12

    @property
    def in_xla(self) -> bool:
        """Whether the backend runs inside XLA (no host callback)."""
        return self.method.in_xla

    @property
    def method(self) -> Backend:
        """The backend's :class:`Backend` (its ``init`` and ``solve``)."""
        return backend_named(self.backend)

    def init(self, qp=None, bands=None):
        """The backend's state before a run of QPs (opaque: pass it to :func:`solve_qp`'s
        ``state``). ``qp``: a QP whose ``P`` and rows every QP of the run shares, so that
        the solvers inside XLA factor them once and hot-start each QP from the last one's
        active set; ``None`` (default) when they change. ``bands``: the banded leading rows
        of ``C`` (:class:`Bands`)."""
        return self.method.init(self, qp, bands)


def as_solver(solver) -> QPSolver:
    """A :class:`QPSolver` from a ``QPSolver`` or a backend name."""
    if isinstance(solver, QPSolver):
        return solver
    if isinstance(solver, str):
        return QPSolver(backend=solver)
    raise ValueError(f"solver must be a backend name or a QPSolver, got {solver!r}")
