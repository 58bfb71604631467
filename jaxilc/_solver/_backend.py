"""What a QP backend is: a state for a run of QPs, and a solve from it."""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING, ClassVar

if TYPE_CHECKING:
    from jaxilc._qp import QP, QPSolution
    from jaxilc._solver._config import QPSolver
    from jaxilc._solver._rows import Bands


class Backend(abc.ABC):
    """One way of solving a :class:`~jaxilc.qp.QP`, named in :class:`~jaxilc.QPSolver`.

    Its state is its own and opaque to the caller: what it keeps from one QP of a run to
    the next (a factorisation, the last active set), or ``None``. ``init`` makes it;
    ``solve`` takes it and returns the next one.
    """

    #: whether the solve runs inside XLA (no host callback: ``vmap`` batches it, a GPU runs it)
    in_xla: ClassVar[bool]

    @abc.abstractmethod
    def init(self, cfg: QPSolver, qp: QP | None, bands: Bands | None):
        """The state before the first solve. ``qp``: a QP whose ``P`` and rows every later
        QP shares (only ``q`` and the bounds change), or ``None`` when they change."""

    @abc.abstractmethod
    def solve(self, cfg: QPSolver, bands: Bands | None, qp: QP, warm: QPSolution, state, active):
        """``(solution, code, iterations, state, path)`` for ``qp`` from ``state``; nothing
        is solved where ``active`` is False (the solution is then zeros)."""
