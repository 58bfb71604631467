"""What ``SQPILC(..., window=)`` saves: the same runs with and without it, in one process.

Run: ``python benchmarks/window.py [--rounds R] [--iterations K] [--long N ...] [--no-letter]``

- **letter**: ``stage.problem()``, NL2 as the machine, NL1 derivatives (its structured
  ``stage.load_jacobian("nl1")``; the window is NL1's 80 samples, so only ``FᵀQF`` uses
  it), constant-velocity start, c = 0.5, η0 = 1 and 0.3;
- **long**: with ``--long N``, a rounded square of N samples (``bench_qp.long_trial``)
  with a windowed MLP of 80 samples (untrained weights, ``jaxilc.models.WindowedMLP``)
  as the model and the machine, ``jacobian="fwd"``: both the Jacobian (160 JVPs instead
  of 2N) and ``FᵀQF`` use the window.

A row is the median step time over the first K iterations of R rounds, the two variants
alternating; and the largest difference of the inputs after K iterations (relative to
their largest entry).
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from flax import nnx

import jaxilc
from jaxilc import stage
from jaxilc.models import WindowedMLP, as_plant


def steps(policy, machine, u0, iterations):
    y = jax.jit(machine)
    state = policy.init(u0, y(u0))
    times = []
    for _ in range(iterations):
        yk = y(policy.input(state))
        jax.block_until_ready(yk)
        t = time.perf_counter()
        state, info = policy.step(state, yk)
        jax.block_until_ready(state.u)
        times.append(time.perf_counter() - t)
        assert not jaxilc.Status.rejected(info.status), jaxilc.Status(int(info.status)).message
    return times, np.asarray(state.u)


def compare(label, make, machine, u0, args):
    policies = {w: make(w) for w in (None, "window")}
    times = {w: [] for w in policies}
    final = {}
    for r in range(args.rounds + 1):  # round 0 compiles
        for w, policy in policies.items():
            t, final[w] = steps(policy, machine, u0, args.iterations)
            if r:
                times[w] += t
    off, on = (1e3 * np.median(times[w]) for w in (None, "window"))
    diff = np.max(np.abs(final[None] - final["window"])) / np.max(np.abs(final[None]))
    print(f"| {label} | {off:.1f} | {on:.1f} | {on / off:.2f} | {diff:.1e} |", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--long", type=int, nargs="*", default=[])
    parser.add_argument("--no-letter", action="store_true", help="only the long trials")
    args = parser.parse_args()
    print(f"`python benchmarks/window.py --rounds {args.rounds} --iterations {args.iterations}"
          + (f" --long {' '.join(map(str, args.long))}" if args.long else "")
          + (" --no-letter" if args.no_letter else "") + "`, "
          + f"{time.strftime('%Y-%m-%d')}, jax {jax.__version__}, {jax.devices()[0].platform}\n")
    print("| workload | ms per step, no window | with window | ratio | max input difference |")
    print("|---|---:|---:|---:|---:|")
    prob, nl2, nl1 = stage.problem(), stage.load_model("nl2"), stage.load_model("nl1")
    u0 = stage.initial_input("constant_velocity")
    for eta0 in () if args.no_letter else (1.0, 0.3):
        def make(w, eta0=eta0):
            return jaxilc.SQPILC(prob, nl1, step_size=jaxilc.power_decay(eta0, 0.5), jacobian=stage.load_jacobian("nl1"),
                                 feasible_start=False, window=stage.WINDOWS["nl1"] if w else None)
        compare(f"letter, NL1, η0 = {eta0:g}", make, nl2, u0, args)
    for n in args.long:
        from bench_qp import long_trial

        problem, _, _ = long_trial(n)
        model = as_plant(WindowedMLP(80, hidden=(32, 32), input_scale=1e-3, output_scale=1e-5, rngs=nnx.Rngs(0)),
                         base=lambda u: u)

        def make(w, problem=problem, model=model):
            return jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(1.0, 0.5), window=80 if w else None)
        compare(f"square, N = {n}, windowed MLP as model and machine, η0 = 1", make, model, problem.target, args)


if __name__ == "__main__":
    main()
