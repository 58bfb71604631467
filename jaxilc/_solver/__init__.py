r"""Dense QP solves from jitted JAX code, one backend a file behind one interface.

Each backend (:class:`Backend`, one registry in :mod:`._config`) makes its own state for a
run of QPs (:meth:`QPSolver.init`) and solves from it; the caller holds that state without
looking inside. Backends:

- ``"auto"``, ``"active_set"``, ``"interior_point"`` (:mod:`._inside`; ``"auto"`` is the
  policy's default for the condensed form): a dual active-set method written in JAX, and
  an interior-point crash start for it. They run inside XLA, so ``jax.vmap`` batches them
  and a GPU can run them; their state keeps a set-up of a constant ``P`` and rows
  (:func:`setup`: P's factor, row norms, the rows' Gram matrix) and the last active set as
  the next QP's hot start.
- ``"proxsuite"`` (``solve_qp``'s default and the reference, :mod:`._proxsuite`) and any qpsolvers backend
  (:mod:`._qpsolvers`): on the host through ``jax.pure_callback`` with
  ``vmap_method="expand_dims"``, so a vmapped batch reaches **one** host call. A member
  that raises or returns non-finite values fails alone (``QPStatus.SOLVER_ERROR``).

Every backend is differentiable through the same ``jax.custom_vjp``: the backward pass
differentiates the KKT conditions at the solution, active set read off the multipliers,

.. math::

    \begin{bmatrix} P & A^\top & G_\mathcal{A}^\top \\ A & 0 & 0 \\ G_\mathcal{A} & 0 & 0\end{bmatrix}
    \begin{bmatrix} dx \\ dy \\ dz_\mathcal{A}\end{bmatrix} =
    -\begin{bmatrix} dP\,x + dq + dA^\top y + dG_\mathcal{A}^\top z_\mathcal{A} \\
    dA\,x - db \\ dG_\mathcal{A} x - d\beta_\mathcal{A}\end{bmatrix}

(``G`` stacks the rows ``C`` and the box, :math:`\beta` the active bound), solved in JAX.
"""

from jaxilc._solver._active_set import WorkingSet, empty_working_set, slots
from jaxilc._solver._backend import Backend
from jaxilc._solver._config import BACKENDS, QPSolver, as_solver
from jaxilc._solver._inside import InsideState
from jaxilc._solver._rows import Bands, Setup, setup
from jaxilc._solver._solve import solve_qp, solve_qp_from
from jaxilc._solver._status import Path, QPStatus

__all__ = ["BACKENDS", "Backend", "Bands", "InsideState", "Path", "QPSolver", "QPStatus", "Setup", "WorkingSet",
           "as_solver", "empty_working_set", "setup", "slots", "solve_qp", "solve_qp_from"]
