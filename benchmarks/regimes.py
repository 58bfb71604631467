"""SQP-ILC's cost in every regime: full and small steps, both starts, one run and a batch,
short and long trials; beside DAQP kept, ProxSuite dense and CasADi + OSQP on the same QPs.

Run: ``pip install -e ".[bench]" && python benchmarks/regimes.py [--quick] [--write docs/benchmarks.md]``

Everything is measured in this run, on whatever device JAX has (``JAX_PLATFORMS=cuda`` on a
GPU machine: jaxilc's default path has no host callback). Each timing: warm-up first,
compiled, median of ``--repeats``. With ``--write`` each part's tables replace the part of the page
between its ``<!-- regimes:PART:begin -->`` and ``<!-- regimes:PART:end -->`` markers
(``PART``: letter, batches, long; a part left out with ``--skip`` keeps what the page has),
stamped with the command, the machine and the date.

1. The letter (``stage.problem()``, N = 314, NL2 as the machine, LM's kept constant
   Jacobian and NL1's changing one), η0 = 1 and 0.3 (c = 0.5, 5 µm noise), both starts: the
   median over the first ``--iterations`` (10) iterations of ``policy.step`` under the defaults, the path it
   took, rejected steps, and the same QPs solved by DAQP kept (set up once, then
   ``update``, hot start), ProxSuite dense and CasADi + OSQP (the first 3 QPs), with the
   relative error of Δu against Clarabel at 1e-12.
2. Batches: a vmapped batch of 16 LM runs (10 iterations) against 16 sequential runs, at
   η0 = 1 and 0.3; the rms curve of a 20-iteration η0 = 1 run against the ProxSuite path.
3. Long trials: a rounded square traced at one speed (binding a/j limits), the demo's
   servo as the machine, its nonlinear model (changing Jacobian) and its linearisation
   (constant), N = 314, 628, 2000 (and 5000 without ``--quick``), 2 axes, η0 = 1: seconds per
   iteration, the growth exponent in N, the process's peak memory, and up to
   ``--compare-up-to`` (2000) DAQP kept on the same QPs, and up to ``--others-up-to`` (628)
   ProxSuite dense and CasADi + OSQP on the first, with the error against Clarabel on it.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import resource
import statistics
import sys
import time

import jax
import numpy as np
from bench_qp import (
    along_a_run,
    casadi_osqp,
    clarabel,
    long_trial,
    median_time,
    proxsuite_dense,
)

import jaxilc
from jaxilc import stage

NOISE = stage.FULL.noise_std
TARGETS = {"lm_full": 0.060, "lm_small": 0.005, "nl1": 0.025}  # the targets, s (on its machine)


class KeptDAQP:
    """DAQP kept as a model: set up on the first QP, then ``update`` and one solve a QP,
    hot-started from the last QP's working set (as a run would use it). Timed once: a
    repeat would start from this QP's own answer."""

    def __init__(self):
        self.model = None

    def __call__(self, qp, new_matrices):
        import daqp

        P, q, _, _, C, l, u, _, _ = qp
        lo, hi = np.maximum(l, -1e30), np.minimum(u, 1e30)
        if self.model is None:
            self.model = daqp.Model()
            self.model.setup(P, q, C, hi, lo, np.zeros(len(lo), dtype=np.int32))
        t0 = time.perf_counter()
        if new_matrices:
            self.model.update(H=P, f=q, A=C, bupper=hi, blower=lo)
        else:
            self.model.update(f=q, bupper=hi, blower=lo)
        x = self.model.solve()[0]
        return time.perf_counter() - t0, np.asarray(x)


def step_times(policy, plant, u0, count, repeats):
    """(times of policy.step, statuses, paths, QPs with their Δu, states, measurements) over
    the first ``count`` iterations."""
    pairs = along_a_run(policy, plant, u0, count, noise=NOISE)
    out = []
    for state, y in pairs:
        t = median_time(lambda s=state, y=y: policy.step(s, y), repeats)
        _, info = policy.step(state, y)
        qp, _ = policy.build_subproblem(state, y)
        out.append((t, int(info.status), int(info.qp_path), jaxilc.qp.QP(*(np.array(a) for a in qp)),
                    np.asarray(info.du).ravel(), state, y))
    return out


def timed_run(policy, plant, u0, count, keep_qps):
    """A run of ``count`` steps, each timed once as it runs (the first compiles): rows of
    (seconds, status, path, QP, Δu); the QPs (numpy) only with ``keep_qps``, and the first
    step's state and measurement. A long trial's QPs hold gigabytes: nothing else is kept."""
    key = jax.random.key(0)
    measure = jax.jit(lambda u, k: plant(u) + NOISE * jax.random.normal(k, u.shape))
    y = measure(u0, key)
    state = policy.init(u0, y)
    rows, first = [], (state, y)
    for i in range(count):
        qp = jaxilc.qp.QP(*(np.array(a) for a in policy.build_subproblem(state, y)[0])) if keep_qps else None
        t0 = time.perf_counter()
        state, info = jax.block_until_ready(policy.step(state, y))
        rows.append((time.perf_counter() - t0, int(info.status), int(info.qp_path), qp, np.asarray(info.du).ravel()))
        y = measure(policy.input(state), jax.random.fold_in(key, i + 1))
    return rows, first


def letter(args, lines, verdicts):
    prob = stage.problem()
    nl2, lm, nl1 = stage.load_model("nl2"), stage.load_model("lm"), stage.load_model("nl1")
    # the case study's protocol: each start applied as it is (the constant-velocity one
    # breaks the limits at the corners), as `jaxilc reproduce` does
    models = {"LM": (lm, {"jacobian": stage.load_jacobian("lm"), "constant_jacobian": True, "feasible_start": False}),
              "NL1": (nl1, {"jacobian": stage.load_jacobian("nl1"), "feasible_start": False,
                             "window": stage.WINDOWS["nl1"]})}
    lines += [("| workload | jaxilc median (min–max) ms | path | rejected | DAQP kept | ProxSuite dense | "
               "CasADi+OSQP (3 QPs) | jaxilc / DAQP | max err jaxilc | max err DAQP |"),
              "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    K = 3 if args.quick else args.iterations
    for eta0 in (1.0, 0.3):
        for start in ("constant_velocity", "time_optimal"):
            u0 = stage.initial_input(start)
            for name, (model, kw) in models.items():
                if name == "NL1" and start == "time_optimal" and (args.quick or args.nl1_once):
                    continue
                policy = jaxilc.SQPILC(prob, model, step_size=jaxilc.power_decay(eta0, 0.5), **kw)
                rows = step_times(policy, nl2, u0, K, args.repeats)
                t = [r[0] for r in rows]
                daqp, prox, cas, err, err_d = KeptDAQP(), [], [], [], []
                t_daqp = []
                for i, (_, status, _, qp, du, state, y) in enumerate(rows):
                    ref = clarabel(qp)
                    td, xd = daqp(qp, name != "LM")
                    t_daqp.append(td)
                    if i < (1 if args.quick else 3):
                        prox.append(proxsuite_dense(qp, 1)[0])
                        if not args.skip_casadi:
                            cas.append(casadi_osqp(policy, state, y, 1)[0])
                    if ref is not None and status == 0:
                        err.append(np.abs(du - ref).max() / np.abs(ref).max())
                        err_d.append(np.abs(xd - ref).max() / np.abs(ref).max())
                med = statistics.median
                paths = sorted({jaxilc.Path(r[2]).name.lower() for r in rows})
                rejected = sum(r[1] != 0 for r in rows)
                label = f"{name}, η0 = {eta0:g}, {start.replace('_', ' ')}"
                lines.append(
                    f"| {label} | **{1e3 * med(t):.1f}** ({1e3 * min(t):.1f}–{1e3 * max(t):.1f}) | "
                    f"{', '.join(paths)} | {rejected} of {len(rows)} | {1e3 * med(t_daqp):.1f} | "
                    f"{1e3 * med(prox):.0f} | " + (f"{1e3 * med(cas):.0f}" if cas else "–") +
                    f" | {med(t) / med(t_daqp):.2f} | " + (f"{max(err):.1e}" if err else "–") + " | "
                    + (f"{max(err_d):.1e}" if err_d else "–") + " |")
                print(lines[-1], flush=True)
                key = "lm_full" if (name == "LM" and eta0 == 1.0) else "lm_small" if name == "LM" else "nl1"
                verdicts.append((label, med(t), TARGETS[key], rejected, med(t_daqp)))


def batches(args, lines):
    prob = stage.problem()
    nl2, lm = stage.load_model("nl2"), stage.load_model("lm")
    u0 = stage.initial_input("constant_velocity")
    keys = jax.random.split(jax.random.key(0), 16)
    lines += ["", ("| batch (LM, constant velocity, 10 iterations) | 16 sequential runs s | one vmapped batch of 16 s | "
                   "speed-up | rejected steps |"), "|---|---:|---:|---:|---:|"]
    for eta0 in (1.0, 0.3):
        policy = jaxilc.SQPILC(prob, lm, step_size=jaxilc.power_decay(eta0, 0.5),
                               jacobian=stage.load_jacobian("lm"), constant_jacobian=True, feasible_start=False)
        one = jax.jit(lambda k, p=policy: jaxilc.run(p, nl2, u0, 10, key=k, noise_std=NOISE).status)
        batch = jax.jit(jax.vmap(lambda k, p=policy: jaxilc.run(p, nl2, u0, 10, key=k, noise_std=NOISE).status))
        reps = 1 if args.quick else min(3, args.repeats)
        t_seq = median_time(lambda one=one: [one(k) for k in keys], reps)
        t_batch = median_time(lambda batch=batch: batch(keys), reps)
        rejected = int(jaxilc.Status.rejected(batch(keys)).sum())
        lines.append(f"| η0 = {eta0:g} | {t_seq:.2f} | {t_batch:.2f} | **{t_seq / t_batch:.2f}×** | {rejected} of 160 |")
        print(lines[-1], flush=True)
    policy = jaxilc.SQPILC(prob, lm, step_size=jaxilc.power_decay(1.0, 0.5), jacobian=stage.load_jacobian("lm"),
                           constant_jacobian=True, feasible_start=False)
    ref = jaxilc.SQPILC(prob, lm, step_size=jaxilc.power_decay(1.0, 0.5), jacobian=stage.load_jacobian("lm"),
                        constant_jacobian=True, solver="proxsuite", feasible_start=False)
    K = 5 if args.quick else 20
    curves = [np.asarray(jaxilc.run(p, nl2, u0, K, key=keys[0], noise_std=NOISE).rms) for p in (policy, ref)]
    diff = np.max(np.abs(curves[0] - curves[1]) / curves[1])
    lines += ["", (f"The rms curve of a {K}-iteration LM run at η0 = 1 (constant velocity) against the same run on "
              f"the ProxSuite path: largest relative difference **{diff:.1e}** (rms {1e6 * curves[0][0]:.1f} → "
              f"{1e6 * curves[0][-1]:.1f} µm).")]
    print(lines[-1], flush=True)


def long_trials(args, lines):
    sizes = args.sizes or ((314, 628, 2000) + (() if args.quick else (5000,)))
    lines += ["", ("| long trials (square, servo, η0 = 1) | N | jaxilc s per iteration | path | rejected | DAQP kept | "
                   "ProxSuite dense (1st QP) | CasADi+OSQP (1st QP) | jaxilc / DAQP | max err jaxilc | peak memory GB |"),
              "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    seconds = {}
    for N in sizes:
        sq, plant, models = long_trial(N)
        for name, (model, constant) in models.items():
            policy = jaxilc.SQPILC(sq, model, step_size=jaxilc.power_decay(1.0, 0.5), constant_jacobian=constant)
            count = 3 if N >= 2000 else 5
            compare = N <= args.compare_up_to
            t0 = time.perf_counter()
            rows, (state0, y0) = timed_run(policy, plant, sq.target, count, keep_qps=compare)
            t = statistics.median([r[0] for r in rows[1:]])  # the first step compiles
            seconds[name, N] = t
            paths = sorted({jaxilc.Path(r[2]).name.lower() for r in rows})
            cells = ["–"] * 5
            if compare:
                daqp, t_daqp, err = KeptDAQP(), [], []
                for i, (_, status, _, qp, du) in enumerate(rows):
                    t_daqp.append(daqp(qp, not constant)[0])
                    ref = clarabel(qp) if i == 0 and N <= args.others_up_to else None
                    if ref is not None and status == 0:
                        err.append(np.abs(du - ref).max() / np.abs(ref).max())
                t_prox = t_cas = None
                if N <= args.others_up_to:
                    t_prox = proxsuite_dense(rows[0][3], 1)[0]
                    t_cas = None if args.skip_casadi else casadi_osqp(policy, state0, y0, 1)[0]
                t_d = statistics.median(t_daqp[1:] or t_daqp)
                cells = [f"{t_d:.3f}", "–" if t_prox is None else f"{t_prox:.2f}",
                         "–" if t_cas is None else f"{t_cas:.2f}", f"{t / t_d:.2f}",
                         f"{max(err):.1e}" if err else "–"]
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # kB: this process so far
            lines.append(f"| {name} | {N} | **{t:.3f}** | {', '.join(paths)} | {sum(r[1] != 0 for r in rows)} of "
                         f"{len(rows)} | " + " | ".join(cells) + f" | {peak:.1f} |")
            print(lines[-1], f"({time.perf_counter() - t0:.0f} s with compiles)", flush=True)
            del rows, state0, y0
    lines += ["", ("jaxilc: each step timed once as a run takes it, the median over the steps after the first "
                   "(which compiles); DAQP kept: the median over the QPs after the first (`update` and a hot start; "
                   "its set-up on the first is not timed); the error is `max|Δu − Δu_ref| / max|Δu_ref|` against Clarabel at "
                   "1e-12 on the first QP; the peak memory is this process's largest resident size so far "
                   f"(it only grows); DAQP up to N = {args.compare_up_to}, the others and the error up to "
                   f"N = {args.others_up_to}.")]
    for name in models:
        Ns = [N for N in sizes if (name, N) in seconds]
        slope = np.polyfit(np.log(Ns), np.log([seconds[name, N] for N in Ns]), 1)[0]
        lines.append(f"\nGrowth with N ({name}): time ∝ N^{slope:.2f} over N = {Ns[0]}…{Ns[-1]}.")
        print(lines[-1], flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="3 iterations, no N = 5000, no NL1 time-optimal")
    parser.add_argument("--skip-casadi", action="store_true")
    parser.add_argument("--iterations", type=int, default=10, help="letter iterations timed (default 10)")
    parser.add_argument("--nl1-once", action="store_true", help="NL1 from the constant-velocity start only")
    parser.add_argument("--sizes", type=int, nargs="+", help="long-trial lengths N (default 314 628 2000 5000)")
    parser.add_argument("--compare-up-to", type=int, default=2000,
                        help="long trials: DAQP kept on the same QPs up to this N (default 2000)")
    parser.add_argument("--others-up-to", type=int, default=628,
                        help="long trials: ProxSuite, CasADi + OSQP and Clarabel's reference up to this N (default 628)")
    parser.add_argument("--skip", nargs="*", default=[], choices=("letter", "batches", "long"))
    parser.add_argument("--write", metavar="PAGE", help="put the tables into PAGE between its markers")
    args = parser.parse_args()
    cpu = platform.processor() or platform.machine()
    device = jax.devices()[0]
    stamp = (f"`python benchmarks/{' '.join([os.path.basename(sys.argv[0])] + sys.argv[1:])}`, "
             f"{datetime.date.today().isoformat()}, jaxilc {jaxilc.__version__}, jax {jax.__version__}, "
             f"{device.platform} ({device.device_kind}), {os.cpu_count()} cores ({cpu}), median of {args.repeats}")
    print(stamp, flush=True)
    parts, verdicts = {}, []
    for name, fn in (("letter", lambda lines: letter(args, lines, verdicts)),
                     ("batches", lambda lines: batches(args, lines)), ("long", lambda lines: long_trials(args, lines))):
        if name not in args.skip:
            parts[name] = lines = [f"Measured by {stamp}."]
            fn(lines)
            if lines[1]:
                lines.insert(1, "")
    if verdicts:
        parts["letter"] += ["", ("| target (the issue's, set on its own machine) | measured here | met | "
                                 "jaxilc / DAQP kept | no rejected step |"), "|---|---:|---|---:|---|"]
        for label, t, target, rejected, t_daqp in verdicts:
            parts["letter"].append(f"| {label}: ≤ {1e3 * target:g} ms | {1e3 * t:.1f} ms | "
                                   f"{'yes' if t <= target else '**no**'} | {t / t_daqp:.2f} | "
                                   f"{'yes' if rejected == 0 else 'no'} |")
    if args.write:
        with open(args.write) as f:
            page = f.read()
        for name, lines in parts.items():
            begin, end = f"<!-- regimes:{name}:begin -->", f"<!-- regimes:{name}:end -->"
            if begin not in page or end not in page:
                raise SystemExit(f"{args.write} has no {begin} / {end} markers")
            text = "\n".join(lines)
            page = re.sub(f"({re.escape(begin)}\n).*?(\n{re.escape(end)})",
                          lambda m, text=text: m.group(1) + text + m.group(2), page, flags=re.DOTALL)
        with open(args.write, "w") as f:
            f.write(page)
        print(f"wrote the tables of {', '.join(parts)} into {args.write}")


if __name__ == "__main__":
    main()
