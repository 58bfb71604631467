"""Robust output constraints on the machine: robust SQP-ILC against the nominal policy.

Run: ``python benchmarks/robust.py [--part lti letter] [--plants 200] [--trials 20] [--figure PATH]``

Every member measures with noise uniform on ``[-nu, nu]`` (a bounded noise, so that the
robust policy's guarantee can be checked exactly), and each trial's measured output is
checked against the tube.

1. ``lti``: a family of LTI plants that no one tuned the method on: two decoupled axes, a
   second-order servo ``K w^2 / (s^2 + 1.4 w s + w^2)`` (ZOH, one sample of delay), the model
   at ``K = 1``, ``w = 2 pi 4 Hz``; the machines draw ``K`` within ±20 % and ``w`` within
   ±15 %. A figure-eight of 2 s at 200 Hz inside a box workspace 5 % (of the path's span)
   larger than the path, v/a limits that bind, eta0 = 1 (full steps). The uncertainty set
   given to the robust policy: two family directions, the gain (``0.2 F``) and the
   bandwidth's chord (``(H(1.15 w0) - H(0.85 w0)) / 2``), and what that affine family misses
   as a per-sample bound ``W`` (the largest ``|G - affine fit|`` over a 9 x 41 grid of gains
   and bandwidths, 2 % added) on a trust region of ``--trust-region`` on the applied step.
2. ``letter``: the case study (NL2 as the machine, LM's constant Jacobian, the refined
   start, eta0 = 0.3 (``--eta0``), c = 0.5, the study's 5 µm noise std as a uniform noise),
   a tube of ``--tube`` µm around the letter and around the first trial's output. Two
   uncertainty sets, each a remainder (one per output axis, or per sample with
   ``--remainder sample``) per unit of step scale on the trust region of the largest pilot
   step: one user-given (what LM misses over the pilot steps, computed on NL2 without
   noise, times 1.5, and the noise bound) and one estimated from the pilots' noisy
   measurements (:func:`jaxilc.estimate_uncertainty`, safety 1.5). The pilot runs are
   nominal runs with other noise draws than the evaluation's. After the table: on how many
   of the steps taken the machine stayed in each set (``|e_t| <= s R_t``, noise-free).

Prints, per policy: members and trials outside the tube, the largest excursion, the final
rms (median over members), the per-iteration time of one policy step (median of a run's
steps, compiled), and for the estimated set the violation rate with its 95 % Clopper-Pearson
interval.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal
import scipy.stats

import jaxilc


@eqx.filter_jit
def trials(policy, plant, u0, key, nu, iterations: int):
    """``iterations`` trials of ``policy`` on ``plant`` from ``u0``, noise uniform on
    ``[-nu, nu]``: measured outputs ``(K+1, N, m)``, inputs ``(K+1, N, m_u)``, statuses ``(K,)``."""
    keys = jax.random.split(key, iterations + 1)
    measure = lambda u, k: plant(u) + nu * jax.random.uniform(k, plant(u).shape, minval=-1.0, maxval=1.0)
    y0 = measure(u0, keys[0])

    def trial(carry, k):
        state, y = carry
        state, info = policy.update(state, y)
        y = measure(policy.input(state), k)
        return (state, y), (y, policy.input(state), info.status)

    _, (ys, us, status) = jax.lax.scan(trial, (policy.init(u0, y0), y0), keys[1:])
    return jnp.concatenate([y0[None], ys]), jnp.concatenate([u0[None], us]), status


def excursion(ys, lower, upper):
    """Each trial's largest excursion beyond the tube (> 0: outside), ``(..., K+1)``."""
    ys = np.asarray(ys)
    return np.max(np.maximum(np.asarray(lower) - ys, ys - np.asarray(upper)), axis=(-2, -1))


def step_time(policy, y, u0, repeats=20):
    """Median seconds of ``policy.step`` over the first ``repeats`` steps of a noise-free run of the model (compiled)."""
    state = policy.init(u0, y(u0))
    jax.block_until_ready(policy.step(state, y(u0)))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        state, _ = jax.block_until_ready(policy.step(state, y(policy.input(state))))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def outside_the_set(plant, F, uncertainty, us):
    """Steps on which the machine left a remainder-only set: ``(steps, of them outside, the
    largest ratio max_t |e_t| / (s R_t))`` over every member, with ``e`` what ``F`` missed
    over the applied step and ``s`` its scale on the trust region (rejected steps skipped)."""
    N, m = us.shape[-2], F.shape[0] // us.shape[-2]
    R = jnp.broadcast_to(uncertainty.remainder, (N, m))
    rho = jnp.broadcast_to(uncertainty.trust_region, us.shape[-2:])

    def ratio(u, v):
        d = v - u
        e = plant(v) - plant(u) - (F @ d.ravel()).reshape(N, m)
        s = jnp.max(jnp.abs(d) / rho)
        return jnp.where(s > 0, jnp.max(jnp.abs(e) / R) / jnp.where(s > 0, s, 1.0), 0.0), s > 0

    r, moved = jax.lax.map(lambda uv: ratio(*uv), (us[:, :-1].reshape(-1, *us.shape[-2:]),
                                                   us[:, 1:].reshape(-1, *us.shape[-2:])))
    r, moved = np.asarray(r), np.asarray(moved)
    return int(moved.sum()), int((r > 1).sum()), float(r.max())


def clopper_pearson(k, n, level=0.95):
    a = (1 - level) / 2
    lo = 0.0 if k == 0 else scipy.stats.beta.ppf(a, k, n - k + 1)
    hi = 1.0 if k == n else scipy.stats.beta.ppf(1 - a, k + 1, n - k)
    return lo, hi


def report(name, ys, rms, lower, upper, seconds):
    ex = excursion(ys, lower, upper)[:, 1:]  # the trials the policy chose (trial 0 is the start)
    out = ex > 0
    lo, hi = clopper_pearson(int(out.sum()), out.size)
    print(f"| {name} | {int(out.any(axis=1).sum())} of {out.shape[0]} | {int(out.sum())} of {out.size} "
          f"({lo:.2%}–{hi:.2%}) | {ex.max() * 1e6:+.1f} | {np.median(rms) * 1e6:.2f} | {seconds * 1e3:.1f} |")
    return out


HEADER = ("| policy | members outside | trials outside (95 % CI) | largest excursion, µm | final rms (median), "
          "µm | ms / step |\n|---|---:|---:|---:|---:|---:|")


# -- 1. the LTI family ----------------------------------------------------------------------

def servo_matrix(n, dt, gain, bandwidth):
    """The lifted ``(2n, 2n)`` matrix of two decoupled second-order servos (ZOH, one sample delay)."""
    num, den = [gain * bandwidth**2], [1.0, 1.4 * bandwidth, bandwidth**2]
    b, a, _ = scipy.signal.cont2discrete((num, den), dt, method="zoh")
    with warnings.catch_warnings():  # scipy's warning on the ZOH numerator's leading zero
        warnings.simplefilter("ignore", scipy.signal.BadCoefficients)
        h = scipy.signal.dlti(b.ravel(), a, dt=dt).impulse(n=n)[1][0].ravel()
    lags = np.subtract.outer(np.arange(n), np.arange(n))
    T = np.where(lags >= 0, h[np.clip(lags, 0, n - 1)], 0.0)
    return np.kron(T, np.eye(2))


def figure_eight(n, dt, size=0.004):
    t = np.arange(n) / n
    ramp = np.sin(np.pi * t) ** 2  # starts and ends at rest
    return np.stack([size * np.sin(2 * np.pi * t), 0.5 * size * np.sin(4 * np.pi * t)], 1) * ramp[:, None]


def lti(args):
    n, dt, w0 = 400, 0.005, 2 * np.pi * 4.0
    xi = figure_eight(n, dt)
    span = xi.max(0) - xi.min(0)
    lower, upper = xi.min(0) - 0.05 * span, xi.max(0) + 0.05 * span
    problem = jaxilc.TrackingProblem(xi, dt, Qa=1e6, Ra=1e-4, v_max=0.05, a_max=0.5, workspace=(lower, upper))
    F = servo_matrix(n, dt, 1.0, w0)
    chord = (servo_matrix(n, dt, 1.0, 1.15 * w0) - servo_matrix(n, dt, 1.0, 0.85 * w0)) / 2
    W = np.zeros_like(F)
    for gain in np.linspace(0.8, 1.2, 9):
        for s in np.linspace(-1.0, 1.0, 41):
            affine = gain * F + s * chord
            W = np.maximum(W, np.abs(servo_matrix(n, dt, gain, w0 * (1 + 0.15 * s)) - affine))
    W *= 1.02
    nu = args.noise
    rng = np.random.default_rng(args.seed)
    gains = rng.uniform(0.8, 1.2, args.plants)
    bands = rng.uniform(0.85, 1.15, args.plants) * w0
    plants = jnp.asarray(np.stack([servo_matrix(n, dt, g, w) for g, w in zip(gains, bands)]))
    Fj = jnp.asarray(F)
    model = lambda u: (Fj @ u.ravel()).reshape(u.shape)
    rho = args.trust_region
    sets = {
        "nominal": None,
        "robust": jaxilc.Uncertainty(F, np.stack([0.2 * F, chord]), W, noise=nu, trust_region=rho),
    }
    u0 = jnp.zeros((n, 2))
    keys = jax.random.split(jax.random.key(args.seed), args.plants)
    print(f"\nLTI family: {args.plants} plants (gain ±20 %, bandwidth ±15 %) x {args.trials} trials, N = {n}, "
          f"noise uniform on ±{nu * 1e6:.3g} µm, trust region {rho * 1e6:g} µm, eta0 = 1, c = 0.5\n")
    print(HEADER)
    out = {}
    for name, unc in sets.items():
        policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(1.0, 0.5), jacobian=Fj,
                               uncertainty=unc)
        run = lambda pol, G, k: trials(pol, lambda u: (G @ u.ravel()).reshape(u.shape), u0, k, nu, args.trials)
        batch = eqx.filter_jit(eqx.filter_vmap(run, in_axes=(None, 0, 0)))  # the policy an argument, not a constant
        parts = [batch(policy, plants[i : i + args.chunk], keys[i : i + args.chunk])
                 for i in range(0, args.plants, args.chunk)]
        ys, us, status = (jnp.concatenate(p) for p in zip(*parts))
        rejected = int(jaxilc.Status.rejected(status).sum())
        rms = jax.vmap(lambda G, u: problem.rms((G @ u.ravel()).reshape(u.shape)))(plants, us[:, -1])
        out[name] = (report(name + (f" ({rejected} rejected)" if rejected else ""), ys, rms, lower, upper,
                            step_time(policy, model, u0)), np.asarray(rms))
    feasible = ~out["nominal"][0].any(axis=1)
    ratio = np.median(out["robust"][1][feasible] / out["nominal"][1][feasible]) if feasible.any() else np.nan
    print(f"\nfinal rms robust / nominal, median over the {int(feasible.sum())} members the nominal policy kept "
          f"inside: {ratio:.3f}; over all members: {np.median(out['robust'][1] / out['nominal'][1]):.3f}")


# -- 2. the letter ---------------------------------------------------------------------------

def letter(args):
    from jaxilc import stage

    base = stage.problem()
    truth, lm = stage.load_model("nl2"), stage.load_model("lm")
    stage.load_jacobian("nl2")
    u0 = stage.initial_input("refined")
    F = stage.load_jacobian("lm")(u0)
    xi, y_start = np.asarray(base.target), np.asarray(truth(u0))
    d = args.tube * 1e-6
    lower, upper = np.minimum(xi, y_start) - d, np.maximum(xi, y_start) + d
    problem = jaxilc.TrackingProblem(xi, base.dt, Qa=base.Qa, Ra=base.Ra, v_max=base.v_max, a_max=base.a_max,
                                     j_max=base.j_max, workspace=(lower, upper))
    nu = args.noise
    schedule = jaxilc.power_decay(args.eta0, 0.5)
    make = lambda unc: jaxilc.SQPILC(problem, lm, step_size=schedule, jacobian=F, uncertainty=unc)
    batch = lambda policy, keys, K: eqx.filter_vmap(lambda k: trials(policy, truth, u0, k, nu, K))(keys)

    # pilot runs of the nominal policy (other noise draws than the evaluation's)
    t = time.perf_counter()
    ys, us, _ = batch(make(None), jax.random.split(jax.random.key(10_000 + args.seed), args.pilots), args.pilot_trials)
    ys, us = np.asarray(ys), np.asarray(us)
    per_sample = args.remainder == "sample"
    estimated = jaxilc.estimate_uncertainty(us, ys, F, noise=nu, safety=1.5, per_sample=per_sample)
    # user-given: what LM misses over the pilot steps per unit of step scale, computed on NL2 itself
    # without noise (what a user with a better model of the machine would give), per sample, times 1.5
    starts, steps = (jnp.asarray(a.reshape(-1, *u0.shape)) for a in (us[:, :-1], np.diff(us, axis=1)))
    missed = jax.lax.map(lambda a: truth(a[0] + a[1]) - truth(a[0]) - (F @ a[1].ravel()).reshape(u0.shape),
                         (starts, steps))
    rho = np.asarray(estimated.trust_region)
    scale = np.max(np.abs(np.asarray(steps)) / rho, axis=(1, 2))
    moved = scale > 0  # a rejected pilot step moved nothing: no sample
    given = jaxilc.Uncertainty(F, remainder=1.5 * np.max(np.abs(np.asarray(missed))[moved] / scale[moved, None, None],
                                                          axis=0 if per_sample else (0, 1)),
                               noise=nu, trust_region=rho)
    print(f"\nThe letter: NL2 as the machine, LM derivatives, refined start, eta0 = {args.eta0}, c = 0.5, tube "
          f"{args.tube:g} µm around the letter and the first trial's output; noise uniform on ±{nu * 1e6:.3g} µm; "
          f"{args.realizations} realizations x {args.trials} trials; pilots: {args.pilots} runs x "
          f"{args.pilot_trials} trials ({time.perf_counter() - t:.0f} s)")
    for name, unc in (("estimated", estimated), ("user-given", given)):
        m = unc.margin(*xi.shape, F.shape[1])
        width = (upper - lower).ravel()
        print(f"  {name} set: margin {np.min(m) * 1e6:.1f}–{np.max(m) * 1e6:.1f} µm (median {np.median(m) * 1e6:.1f}; "
              f"largest at sample {int(np.argmax(m)) // 2}; {int(np.sum(2 * m >= width))} rows where the tube is "
              f"narrower than twice the margin), "
              f"trust region {np.asarray(unc.trust_region) * 1e6} µm")
    print()
    print(HEADER)
    keys = jax.random.split(jax.random.key(args.seed), args.realizations)
    curves, outside = {}, {}
    for name, unc in (("nominal", None), ("robust, user-given set", given), ("robust, estimated set", estimated)):
        policy = make(unc)
        ys, us, status = batch(policy, keys, args.trials)
        status = np.asarray(status)
        counts = {jaxilc.Status(c).name: int((status == c).sum()) for c in np.unique(status) if c != 0}
        rms = np.asarray(jax.vmap(jax.vmap(lambda u: problem.rms(truth(u))))(us))
        label = name + (f" (rejected: {counts})" if counts else "")
        report(label, ys, rms[:, -1], lower, upper, step_time(policy, truth, u0))
        curves[name] = (rms, excursion(ys, lower, upper))
        if unc is not None:
            outside[name] = outside_the_set(truth, F, unc, jnp.asarray(us))
    print()
    for name, (steps, out, worst) in outside.items():
        print(f"{name}: the machine (NL2) left the set on {out} of {steps} steps taken (largest |e| / (s R): "
              f"{worst:.2f})")
    if args.figure:
        from jaxilc.plots import robust_constraints

        robust_constraints(args.figure, curves, tube=d, title="the letter: NL2 as the machine, LM derivatives")
        print(f"\nwrote {args.figure}")
    return curves


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", nargs="+", default=["lti", "letter"], choices=["lti", "letter"])
    parser.add_argument("--plants", type=int, default=200)
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--chunk", type=int, default=25, help="LTI: plants vmapped together (a vmapped active set "
                        "runs every member to the slowest one's iteration count)")
    parser.add_argument("--noise", type=float, default=5e-6 * 3**0.5, help="bound nu of the uniform noise, m")
    parser.add_argument("--trust-region", type=float, default=1e-3, help="LTI: bound on the applied step, m")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--realizations", type=int, default=64, help="letter: noise realizations")
    parser.add_argument("--eta0", type=float, default=0.3, help="letter: the first step size")
    parser.add_argument("--tube", type=float, default=150.0, help="letter: the tube's half-width, µm")
    parser.add_argument("--pilots", type=int, default=4, help="letter: pilot runs for the sets")
    parser.add_argument("--pilot-trials", type=int, default=10, help="letter: trials of each pilot run")
    parser.add_argument("--remainder", choices=["axis", "sample"], default="axis",
                        help="letter: one remainder per output axis (the largest over the samples) or one per sample")
    parser.add_argument("--figure", default=None, help="letter: write the figure here")
    args = parser.parse_args()
    if "lti" in args.part:
        lti(args)
    if "letter" in args.part:
        letter(args)


if __name__ == "__main__":
    main()
