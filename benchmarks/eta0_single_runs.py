"""Single runs of the study's letter at η0 = 0.3 and η0 = 1, with the active-set solver's
default slots and with all of them: rms, rejected steps and time per iteration.

Run: ``python benchmarks/eta0_single_runs.py [--working-sets | --widths [K]]``

NL2 as the machine, c = 0.5, 5 µm noise, one realization, 50 iterations, from the
constant-velocity and the time-optimal starts, LM and NL1 derivatives. Each run is jitted,
warmed up once (another noise seed) and then timed. With η0 = 1, LM's QPs after the first
full step have more active rows than the default slots (``max(128, n/4)``): the steps are
rejected (``Status.SOLVER_ERROR``) unless ``QPSolver("active_set", max_active=n)``.

``--working-sets`` prints instead, for LM's first 8 steps from the constant-velocity start
with all slots (η0 = 0.3 and 1, seed 0), each QP's active rows, active-set iterations and
time, and how many of its active rows were active in the last QP on the same side (what a
hot start keeps) and on the other side.

``--widths K`` times instead one LM study at η0 = 1 with all slots (constant-velocity start,
2 realizations × c in {0.2, 0.5, 0.9}, K iterations, default 10) batched (the default) and
with ``jaxilc.study(width=w)`` for w = 1, 2, each compiled and run once beforehand (another
seed), one after another in this process; it prints the seconds and the largest difference
of the rms curves from the batched study's.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import jaxilc
from jaxilc import stage
from jaxilc.stage._paper import machine


def working_sets(steps=8):
    s = stage.FULL
    letter = {"scale": s.scale, "rounding": s.rounding}
    problem, truth = stage.problem(**letter), machine(s.truth)
    u0 = stage.initial_input("constant_velocity", **letter)
    measure = jax.jit(lambda u, k: truth(u) + s.noise_std * jax.random.normal(k, u.shape))
    print("eta0 step   ms  iterations  active  same side  other side")
    for eta0 in (0.3, 1.0):
        policy = jaxilc.SQPILC(problem, stage.load_model("lm"), step_size=jaxilc.power_decay(eta0, 0.5),
                               jacobian=stage.load_jacobian("lm"), constant_jacobian=True,
                               solver=jaxilc.QPSolver("active_set", max_active=problem.target.size))
        step = jax.jit(lambda state, y, policy=policy: policy.step(state, y))
        key = jax.random.key(0)
        y = measure(u0, key)
        state, last = policy.init(u0, y), {}
        for i in range(steps):
            t0 = time.perf_counter()
            state, info = step(state, y)
            jax.block_until_ready(state.u)
            ms = (time.perf_counter() - t0) * 1e3  # step 1 includes the compile
            ws = state.solver.working_set
            now = {int(r): int(side) for r, side in zip(np.asarray(ws.idx), np.asarray(ws.side)) if r >= 0}
            same = sum(last.get(r) == side for r, side in now.items())
            other = sum(r in last and last[r] != side for r, side in now.items())
            print(f"{eta0:4g} {i + 1:4d} {ms:5.0f} {int(info.qp_iterations):11d} {len(now):7d} {same:10d} {other:11d}",
                  flush=True)
            last = now
            y = measure(policy.input(state), jax.random.fold_in(key, i + 1))


def widths(K=10):
    s = stage.FULL
    letter = {"scale": s.scale, "rounding": s.rounding}
    problem, truth = stage.problem(**letter), machine(s.truth)
    u0 = stage.initial_input("constant_velocity", **letter)
    policy = jaxilc.SQPILC(problem, stage.load_model("lm"), step_size=jaxilc.power_decay(1.0, 0.5),
                           jacobian=stage.load_jacobian("lm"), constant_jacobian=True,
                           solver=jaxilc.QPSolver("active_set", max_active=problem.target.size))
    over = (lambda p: p.step_size.c, np.array([0.2, 0.5, 0.9]))

    def study(width, seed):
        return jaxilc.study(policy, truth, u0, iterations=K, realizations=2, noise_std=s.noise_std, seed=seed,
                            over=over, width=width)

    print(f"LM, eta0 = 1, all slots, 2 realizations x 3 c, {K} iterations")
    batched = None
    for width in (None, 1, 2):
        study(width, 1)  # compile and warm up
        t0 = time.perf_counter()
        rms = study(width, 0).result.rms
        seconds = time.perf_counter() - t0
        batched = rms if batched is None else batched
        print(f"width {width or 'all (6)':>8}: {seconds:7.1f} s   largest rms difference from the batched study "
              f"{np.abs(rms - batched).max() * 1e6:.2e} um", flush=True)


def main():
    s = stage.FULL
    letter = {"scale": s.scale, "rounding": s.rounding}
    problem, truth = stage.problem(**letter), machine(s.truth)
    n = problem.target.size
    print(f"{'start':17s} {'model':5s} {'eta0':>4s} {'slots':>7s}  rms after 0 / 10 / 20 / 50 (um)   rejected  ms/iter")
    for start in ("constant_velocity", "time_optimal"):
        u0 = stage.initial_input(start, **letter)
        for name in ("lm", "nl1"):
            for eta0, slots in ((0.3, None), (1.0, None), (1.0, n)):
                policy = jaxilc.SQPILC(problem, stage.load_model(name), step_size=jaxilc.power_decay(eta0, 0.5),
                                       jacobian=stage.load_jacobian(name), constant_jacobian=name == "lm",
                                       solver=jaxilc.QPSolver("active_set", max_active=slots))
                run = jax.jit(lambda key, policy=policy, u0=u0: jaxilc.run(policy, truth, u0, 50, key=key,
                                                                           noise_std=s.noise_std))
                jax.block_until_ready(run(jax.random.key(0)).rms)
                t0 = time.perf_counter()
                result = run(jax.random.key(1))
                jax.block_until_ready(result.rms)
                seconds = time.perf_counter() - t0
                rms = np.asarray(result.rms) * 1e6
                rejected = int(jaxilc.Status.rejected(result.status).sum())
                print(f"{start:17s} {name:5s} {eta0:4g} {slots or 'default':>7}  {rms[0]:7.1f} {rms[10]:7.1f} "
                      f"{rms[20]:7.1f} {rms[50]:8.2f}   {rejected:3d} of 50  {seconds / 50 * 1e3:7.0f}", flush=True)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--working-sets", action="store_true", help="the active sets of LM's first steps instead")
    parser.add_argument("--widths", type=int, nargs="?", const=10, default=None, metavar="K",
                        help="time a study at eta0 = 1 batched and with width 1 and 2 instead (K iterations)")
    args = parser.parse_args()
    if args.working_sets:
        working_sets()
    elif args.widths:
        widths(args.widths)
    else:
        main()
