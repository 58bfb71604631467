"""The study's three initial inputs on the letter 'r'."""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp

from jaxilc._checks import check_int
from jaxilc.stage._simulator import DT
from jaxilc.stage._stages import check_stage, weights_dir
from jaxilc.stage._target import TARGET_ROUNDING, TARGET_SCALE, round_corners

INITIAL_INPUTS = ("constant_velocity", "time_optimal", "refined")
CONTOUR_TOLERANCE = 20e-6  #: the time-optimal planner's goal for LM's predicted contour error, m
ROUNDING_WIDTHS = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)  #: tried in turn, path samples
REFINE_TUBES = (1e-3, 500e-6, 300e-6, 200e-6, 150e-6, 120e-6, 100e-6, 80e-6, 60e-6, 50e-6, 40e-6, 30e-6)  #: the refinement's deviation bounds, widest first, m
REFINE_ITERATIONS = 4  #: full SQP steps of the offline refinement on NL1 inside each bound


def initial_input(kind: str, n: int = 314, *, scale: float = TARGET_SCALE, rounding: float = TARGET_ROUNDING,
                  stage: str = "precision") -> jax.Array:
    """An initial input ``u0 (n, 2)`` for :func:`~jaxilc.stage.problem` ``(n, scale=, rounding=)``,
    planned with ``stage``'s models (one of :data:`~jaxilc.stage.STAGES`):

    - ``"constant_velocity"``: the target Ξ itself (the letter at constant path speed);
    - ``"time_optimal"``: the same path, feedrate-planned within the v/a/j limits (slow on
      corners, fast on straights, :func:`~jaxilc.stage._planner.time_optimal`) so that LM's
      predicted dynamic contour error stays under :data:`CONTOUR_TOLERANCE`. Where a lap
      with its stops does not fit in ``n`` samples, the corners are first rounded further,
      as little as lets the lap fit (:func:`~jaxilc.stage.round_corners`); the contour
      error is the distance of LM's prediction, less LM's static position-dependent offset
      (a linear model cannot remove that by slowing down), to that path. It runs ahead of
      Ξ on the straights and behind it on the corners;
    - ``"refined"``: the time-optimal input refined offline on NL1 by an optimisation of its
      own, as in the paper, not the study's cost (:func:`refine`): the smoothest input whose
      NL1 output stays within a deviation bound of Ξ, under the v and a limits, the bound
      tightened step by step from 1 mm (or from the start's own deviation where larger)
      while NL1 can meet it.

    Computed on demand (seconds) and cached.
    """
    if kind not in INITIAL_INPUTS:
        raise ValueError(f"initial input kind must be one of {INITIAL_INPUTS}, got {kind!r}")
    n = check_int(n, "n", 8)
    return _initial_input(kind, n, float(scale), float(rounding), check_stage(stage))


def refine(u0, model, jacobian, path, *, tubes=REFINE_TUBES, iterations=REFINE_ITERATIONS, v_max=2.0, a_max=2.0):
    r"""The smoothest input whose ``model`` output stays near ``path``:

    .. math::

        \min_u \sum_i \|\partial^2 u(i)\|^2 + 10^{-2} \sum_i \|f(u)(i) - \Xi(i)\|^2
        \quad \text{s.t.} \quad
        |f(u)(i) - \Xi(i)| \le d \ \text{(each axis, every sample)}, \quad
        |\partial u| \le v_{max}, \quad |\partial^2 u| \le a_{max}

    (no jerk limit; the tracking term only keeps the QP strictly convex, 1e-8 of the
    study's weight relative to the acceleration term), by continuation on ``d``: from
    ``u0``, ``iterations`` full SQP steps on ``model`` (exact derivatives, no noise) inside
    each bound of ``tubes`` in turn (widest first), each from the last accepted input, while
    the QPs stay feasible and the result meets the bound (within 1 %). Where ``u0`` itself
    deviates by more than the widest bound (a large or sharp letter), the continuation
    first walks in, halving the bound from that deviation down to the widest one (steps
    that need not meet their bound). Returns ``(u, d)`` for the tightest bound met."""
    import jaxilc

    bounds = sorted(tubes, reverse=True)
    walk, d = [], float(jnp.abs(model(u0) - path).max())
    while d > bounds[0]:
        walk.append(d)
        d /= 2
    current, best = u0, None
    for tube, walking in [(t, True) for t in walk] + [(t, False) for t in bounds]:  # jacobian None: jacfwd
        prob = jaxilc.TrackingProblem(path, DT, Qa=1e-2, Ra=1.0, v_max=v_max, a_max=a_max,
                                      workspace=(path - tube, path + tube))
        policy = jaxilc.SQPILC(prob, model, step_size=1.0, feasible_start=False,
                               **({} if jacobian is None else {"jacobian": jacobian}))
        with warnings.catch_warnings():  # a rejected step ends the continuation here, below
            warnings.simplefilter("ignore", jaxilc.RejectedStepsWarning)
            result = jaxilc.run(policy, model, current, iterations)
        u = jnp.asarray(result.u[-1])
        solved = bool(jnp.all(result.status == jaxilc.Status.SOLVED))
        if not (solved and float(prob.constraint_violation(u)) <= 1e-9):
            break
        meets = float(jnp.abs(model(u) - path).max()) <= 1.01 * tube
        if not (meets or walking):
            break
        current = u  # a bound of the walk need not be met: it only leads the input inwards
        if meets:
            best = (u, tube)
    if best is None:
        raise RuntimeError(f"the refinement met none of the deviation bounds {tubes} m")
    return best


@functools.cache
def _initial_input(kind: str, n: int, scale: float, rounding: float, stage: str) -> jax.Array:
    from jaxilc.stage import _models
    from jaxilc.stage._planner import time_optimal
    from jaxilc.stage._target import problem

    prob = problem(n, scale=scale, rounding=rounding)
    if kind == "constant_velocity":
        return prob.target
    if kind == "time_optimal":
        lm = _models.read_lm(weights_dir(stage) / "lm.npz")
        static = jnp.sum(lm.H, axis=0)  # the response to an input held still
        dynamic = jax.jit(lambda u: u + lm(u) - (u @ static.T + lm.c[None, :]))
        limits = {"dt": prob.dt, "v_max": float(prob.v_max), "a_max": float(prob.a_max), "j_max": float(prob.j_max)}
        for width in (0.0, *ROUNDING_WIDTHS):
            path = prob.target if width == 0 else round_corners(prob.target, width)
            try:
                return time_optimal(path, dynamic, tolerance=CONTOUR_TOLERANCE, **limits)
            except ValueError:  # the lap does not fit in n samples yet: round more
                continue
        raise RuntimeError(f"no rounding in {ROUNDING_WIDTHS} lets a lap fit in n = {n} samples")
    u, _ = refine(_initial_input("time_optimal", n, scale, rounding, stage), _models.load_model("nl1", stage=stage),
                  _models.load_jacobian("nl1", stage=stage), prob.target, v_max=float(prob.v_max), a_max=float(prob.a_max))
    return u
