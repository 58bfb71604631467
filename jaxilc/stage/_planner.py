r"""A time-optimal feedrate planner: one lap of a closed polyline within v/a/j limits.

The reference is a time re-parametrisation :math:`u_k = \xi(s_k)` of the path polyline
:math:`\xi(s)`, :math:`0 = s_0 \le s_1 \le \dots \le L` (so every :math:`u_k` is on it):

1. **Speed caps** at the vertices. Vertex :math:`i` (arc length :math:`S_i`) turns the path
   by :math:`\theta_i`. In one sample the tool moves :math:`w = v\,dt` and the chord
   :math:`u_{k+1} - u_k` turns by about
   :math:`\Theta_i(w) = \sum_j \theta_j \max(0, 1 - |S_j - S_i| / w)`, so
   :math:`|\Delta^2 u| \approx v\,dt\,\Theta`; at a corner that happens in one sample, so
   :math:`|\Delta^3 u|` is as large. Hence the cap (by bisection)

   .. math:: c_i = \max\{v \le \rho v_{max} :
                 v\,\Theta_i(v\,dt) \le \rho \min(a_{max} dt, j_{max} dt^2)\}

   is :math:`\approx \rho j_{max} dt^2 / \theta` at a sharp corner,
   :math:`v^2 \kappa \le \rho \min(a_{max}, j_{max} dt)` on an arc of curvature
   :math:`\kappa`. It holds over :math:`|s - S_i| \le c_i\,dt` (one sample's travel).
2. **Acceleration**: on a grid :math:`\sigma_j = j h`, :math:`h = L / (20 P)`, the largest
   profile under the caps :math:`\bar c` with :math:`|d(v^2)/ds| \le 2 a_j`
   (:math:`a_j \le a = \rho a_{max}`), at rest at both ends, from a forward and a backward
   pass in closed form: with :math:`A_j = 2h \sum_{i<j} a_i`,

   .. math:: v_j^2 = \min\big(A_j + \min_{k \le j}(\bar c_k^2 - A_k),\;
                            \min_{k \ge j}(\bar c_k^2 + A_k) - A_j\big).

   :math:`v^2` is linear in :math:`s` between grid points (constant acceleration), so
   :math:`t(\sigma)` and :math:`s(t)` are exact; :math:`s` is sampled at :math:`t = k\,dt`.
3. **Jerk**: :math:`s_k` is averaged over the last :math:`m = \lceil 2a / (\rho j_{max} dt) \rceil`
   samples. The sampled acceleration lies in :math:`[-a, a]`, so the average's tangential
   jerk is at most :math:`2a / (m\,dt) \le \rho j_{max}`. (The price: each near-stop lasts
   about :math:`m` samples, little when :math:`m` is small, 4 for the stage's limits, but
   far from jerk-optimal when :math:`j_{max} dt \ll a_{max}`.)
4. **Verification** with the engine's differences :math:`|\Delta^k u| / dt^k \le` lim_k per
   axis: over the arc lengths that produced a violation the caps become 0.8 of the
   planned speed, and 2-4 repeat (a ``RuntimeError`` if that does not converge: a
   violating trajectory is never returned).
5. **Contour tolerance**: :math:`y = \mathrm{model}(u)`; where the distance of
   :math:`y_k` to the polyline exceeds ``tolerance``, over the arc lengths of samples
   :math:`k - m + 1 - 0.02/dt \dots k + 0.01/dt` the caps become 0.85 of the planned speed
   and the :math:`a_j` are multiplied by 0.85; replan (2-4), up to ``max_rounds`` rounds.
   The tolerance is a goal: the first trajectory meeting it is returned, else the one with
   the smallest maximal predicted contour error, the rounds stopping early once a slower
   lap would not fit in ``n`` samples. The v/a/j limits are hard.

Cost: :math:`O(P^2)` memory for the caps, a few plans per round; well under a second for
the letter with the jitted simulator as model. For the stage's limits a lap of the letter
'r' needs about 410-430 samples (the rest-to-rest moves between its nine sharp corners alone
need more than 314 at :math:`a_{max}`), so :func:`jaxilc.stage.initial_input` rounds the
corners first (:func:`jaxilc.stage.round_corners`) to fit the paper's 314.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxilc._checks import check_int

_RHO = 0.9  # internal limits are this fraction of the given ones
_GRID = 20  # arc-length grid intervals per path segment
_VERIFY_ROUNDS = 100
_SLOW = 0.85  # contour round: speed and acceleration factor where the error is too large
_BEFORE, _AFTER = 0.02, 0.01  # s: the samples before/after an error that are slowed down


def _turn_caps(S, theta, dt, c, v_top):
    """Per vertex, the largest v <= v_top with v * Θ_i(v dt) <= c (bisection; Θ grows with v)."""
    dist = np.abs(S[:, None] - S[None, :])
    f = lambda v: v * (theta * np.clip(1 - dist / (v[:, None] * dt), 0, None)).sum(1)
    lo, hi = np.zeros(len(S)), np.full(len(S), v_top)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        ok = f(mid) <= c
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return np.where(f(hi) <= c, hi, lo)


def _plan(cap, acc, h, dt, m, n):
    """Grid speed v, samples s (K + 1) and their running mean s_f (n); s_f None if too long."""
    A, c2 = np.concatenate([[0.0], np.cumsum(2 * h * acc)]), cap**2
    fwd, bwd = A + np.minimum.accumulate(c2 - A), np.minimum.accumulate((c2 + A)[::-1])[::-1] - A
    v = np.sqrt(np.clip(np.minimum(fwd, bwd), 0, None))
    with np.errstate(divide="ignore"):
        t = np.concatenate([[0.0], np.cumsum(2 * h / (v[:-1] + v[1:]))])
    if not np.ceil(t[-1] / dt) + m <= n:
        return v, None, None
    tk = np.arange(int(np.ceil(t[-1] / dt)) + 1) * dt
    j = np.clip(np.searchsorted(t, tk, side="right") - 1, 0, len(v) - 2)
    tau, a = tk - t[j], (v[j + 1] ** 2 - v[j] ** 2) / (2 * h)
    s = np.clip(j * h + v[j] * tau + 0.5 * a * tau**2, j * h, (j + 1) * h)
    s[tk >= t[-1]] = L = h * (len(v) - 1)
    padded = np.concatenate([np.zeros(m - 1), s, np.full(n, L)])
    sf = np.maximum.accumulate(np.clip(np.convolve(padded, np.ones(m) / m, "valid")[:n], 0, L))
    sf[len(s) + m - 2:] = L  # exactly at the end from the first sample whose window is all L
    return v, s, sf


def _region(s, h, lo, hi, mask):
    """Marks in ``mask`` the grid points over the arc lengths s[lo..hi] (clipped indices)."""
    lo, hi = np.clip([lo, hi], 0, len(s) - 1)
    mask[int(s[lo] / h):int(np.ceil(s[hi] / h)) + 1] = True


def _violations(u, dt, lims):
    """(i, k) for each forward difference of order k at sample i over its limit."""
    return [(i, k) for k in (1, 2, 3)
            for i in np.flatnonzero(np.abs(np.diff(u, k, axis=0)).max(1) / dt**k > lims[k - 1])]


def _contour_error(y, path):
    """Distance of each row of ``y`` to the closed polyline through ``path``."""
    d, rel = np.roll(path, -1, 0) - path, y[:, None, :] - path
    t = np.clip((rel * d).sum(-1) / (d * d).sum(-1), 0, 1)
    return np.linalg.norm(rel - t[..., None] * d, axis=-1).min(1)


def _positive_number(x, name):
    try:
        ok = np.ndim(x) == 0 and np.isfinite(float(x)) and float(x) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name} must be a positive finite number, got {x!r}")


def time_optimal(path, model, *, n=None, dt=1 / 400, v_max=2.0, a_max=2.0, j_max=500.0,
                 tolerance=20e-6, max_rounds=30):
    """One lap of the closed ``path`` ``(P, 2)``, as fast as the limits allow, as ``u (n, 2)``.

    ``u`` lies on the path polyline, starts at rest at ``path[0]``, ends at rest there and
    holds; ``|diff(u, k, axis=0)| / dt**k <= (v_max, a_max, j_max)[k - 1]`` per axis (else
    ``RuntimeError``). ``model`` maps ``u (n, 2) -> y (n, 2)``; the lap is slowed down
    locally until the predicted contour error is at most ``tolerance``, a goal rather than
    a guarantee (see the module docstring). ``n`` defaults to ``P``; ``ValueError`` if one
    lap does not fit in ``n`` samples.
    """
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) < 4 or not np.all(np.isfinite(path)):
        raise ValueError(f"path must be a finite (P, 2) array with P >= 4, got shape {path.shape}")
    n = len(path) if n is None else n
    check_int(n, "n")
    check_int(max_rounds, "max_rounds")
    for x, name in zip((dt, v_max, a_max, j_max, tolerance),
                       ("dt", "v_max", "a_max", "j_max", "tolerance")):
        _positive_number(x, name)
    seg = np.roll(path, -1, 0) - path
    if np.any(np.linalg.norm(seg, axis=1) == 0):
        raise ValueError("path must not repeat a point")
    S = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    theta = np.abs((heading - np.roll(heading, 1) + np.pi) % (2 * np.pi) - np.pi)
    theta[0] = 0.0  # the lap starts and ends at rest at path[0]
    a, lims = _RHO * a_max, np.array([v_max, a_max, j_max])
    m = max(1, int(np.ceil(2 * a / (_RHO * j_max * dt) - 1e-9)))
    vc = _turn_caps(S[:-1], theta, dt, _RHO * min(a_max * dt, j_max * dt**2), _RHO * v_max)
    h = S[-1] / (_GRID * len(path))
    cap = np.full(_GRID * len(path) + 1, _RHO * v_max)
    for Si, ci in zip(S[1:-1], vc[1:]):
        g = slice(int((Si - ci * dt) / h), int(np.ceil((Si + ci * dt) / h)) + 1)
        cap[g] = np.minimum(cap[g], ci)
    cap[0] = cap[-1] = 0.0
    acc = np.full(len(cap) - 1, a)  # tangential acceleration limit per grid interval
    lap = np.vstack([path, path[:1]])
    best, best_err = None, np.inf
    for _ in range(max_rounds):
        for _ in range(_VERIFY_ROUNDS):
            v, s, sf = _plan(cap, acc, h, dt, m, n)
            if sf is None:
                break
            u = np.stack([np.interp(sf, S, lap[:, i]) for i in range(2)], 1)
            bad, mask = _violations(u, dt, lims), np.zeros(len(cap), bool)
            if not bad:
                break
            for i, k in bad:
                _region(s, h, i - m + 1, i + k, mask)
            cap[mask] = np.minimum(cap[mask], 0.8 * v[mask])
        else:
            raise RuntimeError("time_optimal could not satisfy the v/a/j limits")
        if sf is None:  # this lap (slowed down for the limits or the tolerance) is too long
            if best is None:
                raise ValueError(f"n = {n} samples are too few for one lap within the v/a/j limits")
            break
        y = np.asarray(model(jnp.asarray(u)))
        if y.shape != u.shape:
            raise ValueError(f"model must return shape {u.shape}, got {y.shape}")
        err = _contour_error(y, path)
        if err.max() < best_err:
            best, best_err = u, err.max()
        if err.max() <= tolerance:
            break
        mask = np.zeros(len(cap), bool)
        for k in np.flatnonzero(err > tolerance):
            _region(s, h, k - m + 1 - int(_BEFORE / dt), k + int(_AFTER / dt), mask)
        cap[mask] = np.minimum(cap[mask], _SLOW * v[mask])
        acc[mask[1:] & mask[:-1]] *= _SLOW
    if _violations(best, dt, lims):  # cannot happen: every candidate was verified above
        raise RuntimeError("time_optimal could not satisfy the v/a/j limits")
    return jnp.asarray(best)
