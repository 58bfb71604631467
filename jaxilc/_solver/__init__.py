r"""Dense QP solves from jitted JAX code, one backend a file behind one interface.

Backends:

- ``"active_set"`` (:mod:`._active_set`; the policy's default for the condensed form): a
  dual active-set method written in JAX. It runs inside XLA, so ``jax.vmap`` batches it
  and a GPU can run it; it takes a kept set-up (:func:`setup`: P's inverse, row norms,
  optionally the rows' Gram matrix), banded rows and a hot start.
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

from jaxilc._solver._active_set import Bands, Setup, WorkingSet, empty_working_set, setup, slots
from jaxilc._solver._config import QPSolver, as_solver
from jaxilc._solver._solve import solve_qp, solve_qp_from
from jaxilc._solver._status import Path, QPStatus

__all__ = ["Bands", "Path", "QPSolver", "QPStatus", "Setup", "WorkingSet", "as_solver", "empty_working_set",
           "setup", "slots", "solve_qp", "solve_qp_from"]
