"""How the verdict on the step-size exponent ``c`` moves as the study's runs converge.

Run: ``python benchmarks/c_to_convergence.py [--iterations K] [--realizations R]``

The full reproduction judges the paper's finding on ``c`` ("c between about 0.3 and 0.6
decreases fast without hurting the steady state") after 10 and after 50 iterations, before
any run has reached its floor. This script runs the same c-grid study (LM derivatives with
the kept set-up, NL2 as the machine, the time-optimal start, η0 and noise of
``stage.FULL``, the full c grid) for ``K`` iterations and prints, for each ``c``, the
median rms after 10, 50, 100, … iterations, how much the median still moved over the last
tenth of the run, and the verdict of the reproduction's own rule (``stage.c_verdict``) with
the late figure taken after 50, 100, … and ``K`` iterations.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import jaxilc
from jaxilc import stage


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=400)
    parser.add_argument("--realizations", type=int, default=stage.FULL.realizations)
    args = parser.parse_args()
    s, K = stage.FULL, args.iterations
    c = np.asarray(s.c_grid)
    policy = jaxilc.SQPILC(stage.problem(), stage.load_model("lm"), step_size=jaxilc.power_decay(s.eta0, s.c),
                           jacobian=stage.load_jacobian("lm"), constant_jacobian=True, feasible_start=False)
    t0 = time.perf_counter()
    res = jaxilc.study(policy, stage.machine(s.truth), stage.initial_input("time_optimal"), iterations=K,
                       realizations=args.realizations, noise_std=s.noise_std, seed=s.seed,
                       over=(lambda p: p.step_size.c, c))
    seconds = time.perf_counter() - t0
    median = np.asarray(res.summary.median) * 1e6  # (C, K+1), µm
    rejected = int(jaxilc.Status.rejected(res.result.status).sum())
    marks = [k for k in (10, 50, 100, 200, 400, 800, 1600) if k < K] + [K]
    print(f"LM derivatives, NL2 machine, time-optimal start, eta0 = {s.eta0}, noise {s.noise_std * 1e6:g} um, "
          f"{args.realizations} realizations, {K} iterations: {seconds:.0f} s, {rejected} steps rejected\n")
    print("median rms (um) after k iterations, and its change over the last tenth of the run:\n")
    print("| c | " + " | ".join(f"k = {k}" for k in marks) + " | last tenth |")
    print("|---" * (len(marks) + 2) + "|")
    tenth = max(1, K // 10)
    for i, ci in enumerate(c):
        moved = (median[i, K - tenth] - median[i, K]) / median[i, K]
        print(f"| {ci:.1f} | " + " | ".join(f"{median[i, k]:.2f}" for k in marks) + f" | {100 * moved:+.2f} % |")
    print("\nthe reproduction's rule (some c in [0.3, 0.6] within 2 % of the best c after 10 and after k "
          "iterations, some smaller and some larger c not):\n")
    print("| late figure after | best c early / late | reproduced |")
    print("|---|---|---|")
    for k in marks[1:]:
        ok, _ = stage.c_verdict(c, median[:, 10] * 1e-6, median[:, k] * 1e-6, 10, k)
        print(f"| {k} iterations | {c[np.argmin(median[:, 10])]:.1f} / {c[np.argmin(median[:, k])]:.1f} | "
              f"{'yes' if ok else 'no'} |")


if __name__ == "__main__":
    main()
