"""Where an SQP-ILC step's time goes on the letter: the parts of ``policy.step`` measured
one by one, to say why a workload misses its target and which part to make faster.

Run: ``python benchmarks/step_parts.py [--iterations 10] [--repeats 3] [--square N ...]``

For LM (kept constant Jacobian) and NL1 (a new Jacobian each QP) derivatives at η0 = 1 and
0.3 (constant-velocity start, NL2 as the machine, 5 µm noise), along the first
``--iterations`` iterations of a run under the defaults, each part compiled and timed
alone (median of ``--repeats``), its median over the iterations:

- **Jacobian**: ``F(u)``, ``jax.jacfwd`` of the model over the whole trajectory;
- **QP build**: the condensed QP (``FᵀQF + R``, ``q``, the rows and bounds), the Jacobian
  included;
- **set-up**: the Cholesky factor of ``P`` and the rows' norms (kept for a constant Jacobian);
- **crash start**: the interior-point iterations, on the steps that took that path;
- **active set**: the rest of ``policy.step`` (the active-set solve, hot-started or
  finishing the crash start, and the step's bookkeeping), and the median of
  ``StepInfo.qp_iterations`` (active-set changes plus interior-point iterations).

``--square N ...`` times the same parts on the long-trial task instead (a rounded square of
``N`` samples, the demo's servo as the machine, η0 = 1, a changing and a constant Jacobian:
the benchmark page's long trials), from the target as the first input.
"""

from __future__ import annotations

import argparse
import statistics

import equinox as eqx
import jax
from bench_qp import along_a_run, long_trial, median_time

import jaxilc
from jaxilc import stage
from jaxilc._solver import _interior_point, setup

NOISE = stage.FULL.noise_std


def parts(policy, plant, u0, count, repeats):
    """Per iteration: (step, Jacobian, build, set-up, crash start or None, iterations, path)."""
    step = policy.step  # jitted
    jac = eqx.filter_jit(lambda p, u: p._jacobian_at(u))
    build = eqx.filter_jit(lambda p, s, y: p.build_subproblem(s, y)[0])
    bands = policy._bands(u0.shape[1])
    set_up = jax.jit(lambda qp: setup(qp, bands))
    crash = jax.jit(lambda qp, kept: _interior_point.crash_start(qp, kept, bands))
    out = []
    for state, y in along_a_run(policy, plant, u0, count, noise=NOISE):
        t_step = median_time(lambda s=state, y=y: step(s, y), repeats)
        _, info = step(state, y)
        qp = build(policy, state, y)
        kept = state.solver.setup if state.solver is not None else None
        t_jac = 0.0 if state.kept is not None else median_time(lambda s=state: jac(policy, s.u), repeats)
        t_build = median_time(lambda s=state, y=y: build(policy, s, y), repeats)
        t_setup = 0.0 if kept is not None else median_time(lambda q=qp: set_up(q), repeats)
        interior = int(info.qp_path) == jaxilc.Path.INTERIOR_POINT
        k = kept if kept is not None else set_up(qp)
        t_crash = median_time(lambda q=qp, k=k: crash(q, k), repeats) if interior else None
        out.append((t_step, t_jac, t_build, t_setup, t_crash, int(info.qp_iterations), interior))
    return out


def row(label, rows):
    """The table's row for ``rows`` from :func:`parts`: medians over the iterations, ms."""
    med = statistics.median
    step, jac, build, set_up = (med(r[i] for r in rows) for i in range(4))
    crash = [r[4] for r in rows if r[4] is not None]
    rest = med(r[0] - r[2] - r[3] - (r[4] or 0.0) for r in rows)
    iters = med(r[5] for r in rows)
    crash_text = f"{1e3 * med(crash):.1f} ({len(crash)} of {len(rows)})" if crash else f"– (0 of {len(rows)})"
    return (f"| {label} | **{1e3 * step:.1f}** | {1e3 * jac:.1f} | {1e3 * build:.1f} | {1e3 * set_up:.1f} | "
            f"{crash_text} | {1e3 * rest:.1f} | {iters:g} |")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--square", type=int, nargs="+", metavar="N", help="the long-trial task at these N")
    args = parser.parse_args()
    header = ("step ms | Jacobian | QP build (Jacobian included) | set-up | crash start (steps on that path) | "
              "active set and the rest | solver iterations |")
    if args.square:
        print("| workload (square, servo, η0 = 1) | N | " + header)
        print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
        for n in args.square:
            problem, machine, models = long_trial(n)
            for name, (model, constant) in models.items():
                policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(1.0, 0.5),
                                       constant_jacobian=constant)
                rows = parts(policy, machine, problem.target, args.iterations, args.repeats)
                print(row(f"{name} | {n}", rows), flush=True)
        return
    prob = stage.problem()
    nl2 = stage.load_model("nl2")
    models = {"LM": (stage.load_model("lm"), {"jacobian": stage.load_jacobian("lm"), "constant_jacobian": True}),
              "NL1": (stage.load_model("nl1"), {"jacobian": stage.load_jacobian("nl1"),
                                                 "window": stage.WINDOWS["nl1"]})}
    u0 = stage.initial_input("constant_velocity")
    print("| workload (letter, constant velocity) | " + header)
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for eta0 in (1.0, 0.3):
        for name, (model, kw) in models.items():
            policy = jaxilc.SQPILC(prob, model, step_size=jaxilc.power_decay(eta0, 0.5), feasible_start=False, **kw)
            rows = parts(policy, nl2, u0, args.iterations, args.repeats)
            print(row(f"{name}, η0 = {eta0:g}", rows), flush=True)


if __name__ == "__main__":
    main()
