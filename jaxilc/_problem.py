r"""The tracking problem of the paper: cost, limits, workspace, difference operators.

.. math::

    \min_{u,p}\; J(u,p) = \sum_{i=1}^{N} \|p(i)-\Xi(i)\|^2_{Q_a}
        + \sum_{i=1}^{N-2} \|\partial^2 u(i)\|^2_{R_a}

    \text{s.t.}\; p = f(u),\quad p(i)\in\mathcal W,\quad
    |\partial u| \le v_{max},\; |\partial^2 u| \le a_{max},\; |\partial^3 u| \le j_{max}

with :math:`\partial^n` the ``n``-th forward difference divided by :math:`dt^n`, every one
that exists (``N - n`` of them), limits per input axis.

Flattening convention used everywhere: a trajectory ``(N, m)`` is flattened row-major, so
entry ``(i, a)`` sits at ``i * m + a`` and a difference operator on the flat vector is
``kron(D_n, I_m)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._checks import as_array, as_trajectory, check_nonnegative, check_positive, is_concrete

_LIMIT_NAMES = ("v_max", "a_max", "j_max")


def _weight(w, name: str) -> jax.Array:
    """A weight as given: scalar, per-axis vector or symmetric PSD matrix."""
    arr = as_array(w, name, ndim=(0, 1, 2))
    if arr.ndim < 2:
        check_nonnegative(arr, name)
    else:
        if arr.shape[0] != arr.shape[1]:
            raise ValueError(f"{name} must be square, got shape {arr.shape}")
        if is_concrete(arr):
            a = np.asarray(arr)
            if not np.allclose(a, a.T, rtol=1e-12, atol=0.0):
                raise ValueError(f"{name} must be symmetric")
            if np.linalg.eigvalsh(a).min() < -1e-12 * max(1.0, np.abs(a).max()):
                raise ValueError(f"{name} must be positive semi-definite")
    return arr


def _weight_matrix(w: jax.Array, dim: int, name: str) -> jax.Array:
    if w.ndim == 0:
        return w * jnp.eye(dim)
    if w.shape[0] != dim:
        raise ValueError(f"{name} has {w.shape[0]} axes but the trajectory has {dim}")
    return jnp.diag(w) if w.ndim == 1 else w


def difference_matrix(n_samples: int, order: int, dt: float) -> jax.Array:
    r"""The ``(N - order, N)`` matrix :math:`D_n` of ``order``-th forward differences / dt^order.

    Built from JAX operations, so that under ``jit`` it is computed in the program (and left
    out where nothing reads it) instead of being captured as a constant: at N = 5000 the
    limit rows' operators would be gigabytes of constants."""
    return jnp.diff(jnp.eye(n_samples), n=order, axis=0) / dt**order


def difference_adjoint(w: jax.Array, order: int, dt: float) -> jax.Array:
    r""":math:`D_n^\top w` along axis 0 in :math:`O(N)`: ``w`` ``(N - order, …)`` to
    ``(N, …)`` (each first difference's adjoint is minus the difference of ``w`` padded with
    a zero at each end)."""
    pad = [(1, 1)] + [(0, 0)] * (w.ndim - 1)
    for _ in range(order):
        w = -jnp.diff(jnp.pad(w, pad), axis=0)
    return w / dt**order


class TrackingProblem:
    r"""Target, sample time, weights, limits and workspace of an ILC tracking problem.

    Args:
        target: :math:`\Xi`, shape ``(N, m)``.
        dt: sample time in seconds, positive.
        Qa: output weight: scalar, per-output-axis ``(m,)`` or a PSD ``(m, m)`` matrix.
        Ra: input-acceleration weight: scalar, per-input-axis ``(m_u,)`` or ``(m_u, m_u)``.
        v_max, a_max, j_max: limits on the input's velocity, acceleration and jerk,
            :math:`|\partial^n u(i)| \le \ell_n` with :math:`\partial^n` the n-th forward
            difference divided by :math:`dt^n` (every difference that exists: ``N - n`` of
            them), in the input's unit per :math:`s^n` (m/s, m/s², m/s³ for an input in m);
            ``None`` (absent), a scalar or per input axis; ``inf`` entries leave an axis free.
        workspace: ``(lower, upper)`` box on the output samples, each a scalar or ``(m,)``
            (the same box for every sample) or ``(N, m)`` (a box per sample: a tube around
            a path, e.g. ``(target - d, target + d)``).

    Examples:
        >>> import jax.numpy as jnp
        >>> prob = TrackingProblem(jnp.zeros((50, 2)), 0.01, a_max=2.0)
        >>> prob.n_samples, prob.n_outputs
        (50, 2)

    The object is a pytree: arrays are leaves (so weights may be traced and vmapped),
    ``dt`` and which limits exist are static.
    """

    def __init__(
        self,
        target,
        dt: float,
        *,
        Qa=1e6,
        Ra=1e-2,
        v_max=None,
        a_max=None,
        j_max=None,
        workspace=None,
    ):
        target = as_trajectory(target, "target")
        if target.shape[0] < 4:
            hint = ": is it transposed? pass target.T" if target.shape[1] >= 4 else ""
            raise ValueError(f"target needs (N, m) with at least N = 4 samples (rows), got shape "
                             f"{target.shape}{hint}")
        if isinstance(dt, jax.core.Tracer) or np.ndim(dt) != 0:
            raise ValueError("dt must be a Python float (it is static, never traced)")
        dt = float(dt)
        if not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be positive and finite, got {dt}")
        m = target.shape[1]
        Qa = _weight_matrix(_weight(Qa, "Qa"), m, "Qa")
        Ra = _weight(Ra, "Ra")
        limits = {}
        for name, lim in zip(_LIMIT_NAMES, (v_max, a_max, j_max)):
            if lim is not None:
                lim = as_array(lim, name, ndim=(0, 1), allow_inf=True)
                check_positive(lim, name)
            limits[name] = lim
        axes = {n: a.shape[0] for n, a in [("Ra", Ra), *limits.items()] if a is not None and a.ndim}
        if len(set(axes.values())) > 1:
            raise ValueError(f"per-input-axis arguments disagree on the number of axes: {axes}")
        if workspace is not None:
            workspace = self._check_workspace(workspace, target)
        self._set(target, dt, Qa, Ra, limits, workspace)

    @staticmethod
    def _check_workspace(workspace, target):
        try:
            lower, upper = workspace
        except (TypeError, ValueError) as err:
            raise ValueError("workspace must be a (lower, upper) pair") from err
        m = target.shape[1]
        bounds = []
        for name, b in (("workspace lower", lower), ("workspace upper", upper)):
            b = as_array(b, name, ndim=(0, 1, 2), allow_inf=True)
            if b.ndim == 1 and b.shape[0] != m:
                raise ValueError(f"{name} has {b.shape[0]} axes but target has {m}")
            if b.ndim == 2 and b.shape != target.shape:
                raise ValueError(f"{name} has shape {b.shape}: a bound per sample needs the target's {target.shape}")
            bounds.append(b if b.ndim == 2 else jnp.broadcast_to(b, (m,)))
        if bounds[0].ndim != bounds[1].ndim:
            bounds = [jnp.broadcast_to(b, target.shape) for b in bounds]
        lower, upper = bounds
        if is_concrete((lower, upper, target)):
            lo, hi, xi = np.asarray(lower), np.asarray(upper), np.asarray(target)
            if np.any(lo >= hi):
                where = "" if lo.ndim == 1 else f" at sample {int(np.argmax(np.any(lo >= hi, axis=1)))}"
                raise ValueError(f"workspace is empty or inverted{where}: lower >= upper")
            outside = np.any((xi < lo) | (xi > hi), axis=1)
            if outside.any():
                i = int(np.argmax(outside))
                raise ValueError(
                    f"target leaves the workspace at sample {i}: {xi[i]} not in [{lo}, {hi}]"
                )
        return lower, upper

    def _set(self, target, dt, Qa, Ra, limits, workspace):
        self.target = target
        self.dt = dt
        self.Qa = Qa
        self.Ra = Ra
        self.v_max, self.a_max, self.j_max = (limits[n] for n in _LIMIT_NAMES)
        self.workspace = workspace

    # -- pytree ----------------------------------------------------------------------------
    def tree_flatten(self):
        limits = (self.v_max, self.a_max, self.j_max)
        return (self.target, self.Qa, self.Ra, limits, self.workspace), self.dt

    @classmethod
    def tree_unflatten(cls, dt, children):
        target, Qa, Ra, limits, workspace = children
        obj = object.__new__(cls)
        obj._set(target, dt, Qa, Ra, dict(zip(_LIMIT_NAMES, limits)), workspace)
        return obj

    # -- sizes -----------------------------------------------------------------------------
    @property
    def n_samples(self) -> int:
        return self.target.shape[0]

    @property
    def n_outputs(self) -> int:
        return self.target.shape[1]

    @property
    def n_inputs(self) -> int | None:
        """Input axes implied by per-axis ``Ra``/limits, or ``None`` if any count fits."""
        for a in (self.Ra, self.v_max, self.a_max, self.j_max):
            if a is not None and a.ndim:
                return a.shape[0]
        return None

    def limits(self) -> list[tuple[int, jax.Array]]:
        """``[(order, limit), ...]`` for each limit that is set (1: v, 2: a, 3: j)."""
        lims = (self.v_max, self.a_max, self.j_max)
        return [(order, lim) for order, lim in enumerate(lims, start=1) if lim is not None]

    # -- operators -------------------------------------------------------------------------
    def difference(self, u: jax.Array, order: int) -> jax.Array:
        r""":math:`\partial^n u`, shape ``(N - n, m_u)``."""
        return jnp.diff(u, n=order, axis=0) / self.dt**order

    def difference_operator(self, order: int, n_inputs: int) -> jax.Array:
        """``kron(D_order, I_{m_u})``: the difference on the flattened input."""
        return jnp.kron(difference_matrix(self.n_samples, order, self.dt), jnp.eye(n_inputs))

    def input_weight(self, n_inputs: int) -> jax.Array:
        """``Ra`` as an ``(m_u, m_u)`` matrix."""
        return _weight_matrix(self.Ra, n_inputs, "Ra")

    # -- cost ------------------------------------------------------------------------------
    def cost(self, u: jax.Array, p: jax.Array) -> jax.Array:
        r""":math:`J(u, p)`."""
        e = p - self.target
        acc = self.difference(u, 2)
        Ra = self.input_weight(u.shape[1])
        return jnp.einsum("ia,ab,ib->", e, self.Qa, e) + jnp.einsum("ia,ab,ib->", acc, Ra, acc)

    def cost_gradient(self, u: jax.Array, p: jax.Array) -> tuple[jax.Array, jax.Array]:
        r""":math:`(\nabla_u J, \nabla_p J)`, shaped like ``u`` and ``p``.

        :math:`\nabla_p J = 2 (p - \Xi) Q_a`, :math:`\nabla_u J = 2 D_2^\top (\partial^2 u) R_a`.
        """
        Ra = self.input_weight(u.shape[1])
        g_acc = 2.0 * self.difference(u, 2) @ Ra
        g_u = difference_adjoint(g_acc, 2, self.dt)
        return g_u, 2.0 * (p - self.target) @ self.Qa

    def cost_hessian(self, n_inputs: int) -> tuple[jax.Array, jax.Array]:
        r"""Flat :math:`(\nabla^2_u J, \nabla^2_p J) = (2\,D_2^\top D_2 \otimes R_a,\; 2\, I_N \otimes Q_a)`."""
        D2tD2 = difference_adjoint(difference_matrix(self.n_samples, 2, self.dt), 2, self.dt)  # O(N^2), not N^3
        R = 2.0 * jnp.kron(D2tD2, self.input_weight(n_inputs))
        Q = 2.0 * jnp.kron(jnp.eye(self.n_samples), self.Qa)
        return R, Q

    def rms(self, y: jax.Array) -> jax.Array:
        r""":math:`\sqrt{\tfrac1N \sum_i \|y(i) - \Xi(i)\|^2}` (same units as the target)."""
        return jnp.sqrt(jnp.mean(jnp.sum((y - self.target) ** 2, axis=-1), axis=-1))

    def limit_excess(self, u: jax.Array) -> jax.Array:
        r"""Largest relative excess of ``u`` over its v/a/j limits,
        :math:`\max(0, \max_{n,i,a} |\partial^n u_a(i)| / \ell_{n,a} - 1)`: 0 when every
        limit holds (up to the QP's round-off, about 1e-11), 0.05 for an input 5 % over a limit."""
        worst = [jnp.zeros(())]
        for order, lim in self.limits():
            d = jnp.abs(self.difference(u, order))
            lim = jnp.broadcast_to(lim, d.shape)
            ratio = jnp.where(lim > 0, d / jnp.where(lim > 0, lim, 1.0), jnp.where(d > 0, jnp.inf, 0.0))
            worst.append(jnp.max(ratio) - 1.0)
        return jnp.maximum(jnp.max(jnp.stack(worst)), 0.0)

    def constraint_violation(self, u: jax.Array, p: jax.Array | None = None) -> jax.Array:
        """Largest violation of any input limit (and workspace, if ``p`` given); ``<= 0`` is feasible."""
        worst = [jnp.asarray(-jnp.inf)]
        for order, lim in self.limits():
            worst.append(jnp.max(jnp.abs(self.difference(u, order)) - lim))
        if p is not None and self.workspace is not None:
            lower, upper = (jnp.broadcast_to(b, p.shape) for b in self.workspace)
            worst.append(jnp.max(jnp.maximum(lower - p, p - upper)))
        return jnp.max(jnp.stack(worst))


jax.tree_util.register_pytree_node(
    TrackingProblem, TrackingProblem.tree_flatten, TrackingProblem.tree_unflatten
)
