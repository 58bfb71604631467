"""What one tuning step costs: the gradient of a tuning objective (one batched forward and
one backward pass through every trial, QP and model call) against the forward pass alone.

Run: ``python benchmarks/tune_cost.py [--repeats R]``

For each workload (``R`` = 8 noise realizations, 1 µm noise, ``K`` = 10 iterations, tuned:
η0 and c of the power decay) it prints, each timing compiled and the median of repeats:
the forward-only :func:`jaxilc.study`, the objective's value (forward, vmapped), its value
and gradient, and the backward pass's cost as a multiple of the forward one. Workloads:
the letter (``jaxilc.stage.problem()``, N = 314, NL2 as the machine) with LM (constant
Jacobian) and with NL1 (a new ``jax.jacfwd`` Jacobian each QP, so the backward pass
differentiates the Jacobian too), and the rounded square of ``bench_qp.py`` (binding a/j
limits, the nonlinear servo as model), a task the tuning code was not written around.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import numpy as np

import jaxilc
from jaxilc import stage
from jaxilc.demo import servo_plant


def median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def workloads():
    from bench_qp import rounded_square

    prob, nl2 = stage.problem(), stage.load_model("nl2")
    u0 = stage.initial_input("time_optimal")
    yield "letter, LM derivatives", jaxilc.SQPILC(
        prob, stage.load_model("lm"), step_size=jaxilc.power_decay(0.9, 0.5),
        jacobian=stage.load_jacobian("lm"), constant_jacobian=True), nl2, u0
    yield "letter, NL1 derivatives", jaxilc.SQPILC(
        prob, stage.load_model("nl1"), step_size=jaxilc.power_decay(0.9, 0.5),
        jacobian=stage.load_jacobian("nl1")), nl2, u0
    target = rounded_square(314)
    square = jaxilc.TrackingProblem(target, stage.DT, Qa=1e6, Ra=1e-4, v_max=2.0, a_max=5.0, j_max=3000.0,
                                    workspace=(-0.01, 0.01))
    yield "square, nonlinear servo model", jaxilc.SQPILC(
        square, servo_plant(stage.DT, friction=0.3, coupling=0.01), step_size=jaxilc.power_decay(0.9, 0.5)), \
        servo_plant(stage.DT), target


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    R, K = 8, 10
    print(f"jaxilc {jaxilc.__version__}, {jax.devices()[0].platform}; R = {R} realizations, K = {K} iterations, "
          f"median of {args.repeats} repeats (compiled)")
    print(f"{'workload':32s} {'study':>8s} {'value':>8s} {'grad':>8s} {'backward/forward':>17s}")
    for name, policy, plant, u0 in workloads():
        objective = jaxilc.TuningObjective(policy, plant, u0, iterations=K, realizations=R, noise_std=1e-6,
                                           tuned=lambda p: (p.step_size.eta0, p.step_size.c),
                                           bounds=("unit", "positive"))
        theta = objective.theta0
        study = median_time(lambda p=policy, f=plant, u=u0: jaxilc.study(
            p, f, u, iterations=K, realizations=R, noise_std=1e-6), args.repeats)
        value = median_time(lambda o=objective, t=theta: o.evaluate(t, grad=False), args.repeats)
        grad = median_time(lambda o=objective, t=theta: o.evaluate(t), args.repeats)
        print(f"{name:32s} {study:7.3f}s {value:7.3f}s {grad:7.3f}s {(grad - value) / value:16.2f}x")
    print("\nbackward/forward = (value and gradient - value) / value; the issue's bound is 3x")


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
