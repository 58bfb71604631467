"""The study's three initial inputs on the letter 'r'."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._checks import check_int

INITIAL_INPUTS = ("constant_velocity", "time_optimal", "refined")
REFINE_ITERATIONS = 15  #: full SQP steps of the offline refinement on NL1
CONTOUR_TOLERANCE = 20e-6  #: the time-optimal planner's goal for LM's predicted contour error, m
ROUNDING_WIDTHS = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)  #: tried in turn, path samples


def round_corners(path, width: float) -> jax.Array:
    """A closed lap ``path (P, 2)`` with its corners rounded: periodic Gaussian smoothing
    with standard deviation ``width`` samples, resampled at ``P`` equal arc lengths."""
    path = np.asarray(path)
    P = len(path)
    lag = np.arange(P) - P // 2
    kernel = np.exp(-0.5 * (lag / width) ** 2)
    kernel = np.fft.ifftshift(kernel / kernel.sum())
    smooth = np.real(np.fft.ifft(np.fft.fft(path, axis=0) * np.fft.fft(kernel)[:, None], axis=0))
    lap = np.vstack([smooth, smooth[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lap, axis=0), axis=1))])
    grid = np.arange(P) * s[-1] / P
    return jnp.asarray(np.stack([np.interp(grid, s, lap[:, i]) for i in range(2)], axis=1))


def initial_input(kind: str, n: int = 314) -> jax.Array:
    """An initial input ``u0 (n, 2)`` for :func:`problem` ``(n)``:

    - ``"constant_velocity"``: the target Ξ itself (the letter at constant path speed);
    - ``"time_optimal"``: the same path, feedrate-planned within the v/a/j limits (slow on
      corners, fast on straights, :func:`~jaxilc.stage._planner.time_optimal`) so that LM's
      predicted dynamic contour error stays under :data:`CONTOUR_TOLERANCE`. A lap of the
      letter with stops at its nine sharp corners does not fit in 0.785 s at 2 m/s², so the
      corners are first rounded, as little as lets the lap fit (:func:`round_corners`);
      the contour error is the distance of LM's prediction, less LM's static
      position-dependent offset (a linear model cannot remove that by slowing down), to
      the rounded path. It runs ahead of Ξ on the straights and behind it on the corners;
    - ``"refined"``: the time-optimal input refined offline on NL1 by the engine
      (:data:`REFINE_ITERATIONS` full SQP steps with NL1 as both plant and model, no noise).

    Computed on demand (seconds) and cached.
    """
    if kind not in INITIAL_INPUTS:
        raise ValueError(f"initial input kind must be one of {INITIAL_INPUTS}, got {kind!r}")
    n = check_int(n, "n", 8)
    return _initial_input(kind, n)


@functools.cache
def _initial_input(kind: str, n: int) -> jax.Array:
    import jaxilc
    from jaxilc.stage import _models, letter_r, load_jacobian, load_model, problem
    from jaxilc.stage._planner import time_optimal

    if kind == "constant_velocity":
        return letter_r(n)
    prob = problem(n)
    if kind == "time_optimal":
        lm = _models.read_lm(_models.WEIGHTS_DIR / "lm.npz")
        static = jnp.sum(lm.H, axis=0)  # the response to an input held still
        dynamic = jax.jit(lambda u: u + lm(u) - (u @ static.T + lm.c[None, :]))
        limits = {"dt": prob.dt, "v_max": float(prob.v_max), "a_max": float(prob.a_max), "j_max": float(prob.j_max)}
        for width in ROUNDING_WIDTHS:
            try:
                return time_optimal(round_corners(letter_r(n), width), dynamic, tolerance=CONTOUR_TOLERANCE, **limits)
            except ValueError:  # the lap does not fit in n samples yet: round more
                continue
        raise RuntimeError(f"no rounding in {ROUNDING_WIDTHS} lets a lap fit in n = {n} samples")
    nl1 = load_model("nl1")
    policy = jaxilc.SQPILC(prob, nl1, step_size=1.0, jacobian=load_jacobian("nl1"))
    result = jaxilc.run(policy, nl1, _initial_input("time_optimal", n), REFINE_ITERATIONS)
    return jnp.asarray(result.u[-1])
