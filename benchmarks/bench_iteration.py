"""Time one SQP-ILC iteration at N = 314 against the paper's way (OSQP through CasADi).

Run: ``pip install -e ".[bench]" && python benchmarks/bench_iteration.py [--repeats R]``

Prints, all measured in this run (warm-up first, compiled, median of repeats):
  1. one policy step (Jacobian + QP build + scaling + ProxSuite solve + update) with a
     linear model (constant Jacobian) and with a nonlinear model (new Jacobian each step);
  2. the same QPs solved by OSQP through ``casadi.conic(..., 'osqp')`` on the sparse full
     form at the same tolerance, the ratio, and the relative difference of the solutions;
  3. variants: full vs condensed form, scaling on/off, warm start, jacfwd vs jacrev;
  4. a vmapped batch of 16 runs against 16 sequential runs, and the compile time of run().
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import numpy as np

import jaxilc
from jaxilc._qp import build_full
from jaxilc.demo import lissajous_target, servo_plant

DT = 1 / 400
EPS = 1e-12  # jaxilc default
EPS_OSQP = 1e-9  # with polishing; the error of its solution is printed beside ours


def median_time(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # warm-up (and compile)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def setup():
    target = lissajous_target(314, DT)
    problem = jaxilc.TrackingProblem(
        target, DT, Qa=1e6, Ra=1e-2, v_max=2.0, a_max=2.0, j_max=500.0, workspace=(-0.01, 0.01)
    )
    plant = servo_plant(DT)
    linear = servo_plant(DT, friction=0.0, coupling=0.0)
    nonlinear = servo_plant(DT, friction=0.3, coupling=0.01)
    return problem, plant, linear, nonlinear


def states_along_a_run(policy, plant, u0, count):
    """(state, y) pairs at the first ``count`` iterations of a noise-free run."""
    y = plant(u0)
    state = policy.init(u0, y)
    out = []
    for _ in range(count):
        out.append((state, y))
        state, _ = policy.step(state, y)
        y = plant(policy.input(state))
    return out


def sparse_dm(M):
    import casadi as ca
    from scipy import sparse

    S = sparse.csc_matrix(np.where(np.abs(M) > 0, M, 0.0))
    return ca.DM(ca.Sparsity(S.shape[0], S.shape[1], S.indptr.tolist(), S.indices.tolist()), S.data)


def bench_casadi(policy, pairs, repeats):
    """OSQP via CasADi on the sparse full-form QPs the policy solves at these states."""
    import casadi as ca

    rows = []
    for state, y in pairs:
        F = jaxilc.model_jacobian(policy.model, state.u)
        R, _ = policy.problem.cost_hessian(2)
        qp = jax.tree_util.tree_map(np.asarray, build_full(policy.problem, state.u, state.p, y, F, R))
        P, q, A, b, C, l, u, lb, ub = qp
        Acon = np.vstack([A, C])
        h, a = sparse_dm(P), sparse_dm(Acon)
        opts = {"osqp": {"eps_abs": EPS_OSQP, "eps_rel": EPS_OSQP, "max_iter": 200_000, "verbose": False, "polish": True},
                "error_on_fail": False}
        solver = ca.conic("S", "osqp", {"h": h.sparsity(), "a": a.sparsity()}, opts)
        big = 1e20
        args = dict(h=h, g=ca.DM(q), a=a, lba=ca.DM(np.concatenate([b, np.maximum(l, -big)])),
                    uba=ca.DM(np.concatenate([b, np.minimum(u, big)])),
                    lbx=ca.DM(np.maximum(lb, -big)), ubx=ca.DM(np.minimum(ub, big)))
        t = median_time(lambda: solver(**args), repeats)
        x = np.asarray(solver(**args)["x"]).ravel()
        ours = policy.solve_subproblem(state, y)[0]
        ours_x = np.concatenate([np.asarray(ours.du).ravel(), np.asarray(ours.dp).ravel()])
        ref, ref_status, _ = policy.solve_subproblem(state, y, solver=jaxilc.QPSolver(backend="clarabel", eps_abs=1e-12))
        ref_x = np.concatenate([np.asarray(ref.du).ravel(), np.asarray(ref.dp).ravel()])
        if int(ref_status) != jaxilc.Status.SOLVED:  # Clarabel gave up: no reference here
            ref_x = np.full_like(ref_x, np.nan)
        rel = lambda a: np.abs(a - ref_x).max() / np.abs(ref_x).max()  # noqa: E731
        rows.append((t, rel(x), rel(ours_x), np.abs(x - ours_x).max() / np.abs(ours_x).max(),
                     solver.stats()["return_status"]))
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    R = args.repeats
    problem, plant, linear, nonlinear = setup()
    u0 = problem.target
    print(f"N = {problem.n_samples}, 2 axes, ProxSuite eps_abs = {EPS:g}, OSQP eps = {EPS_OSQP:g} + polish, "
          f"median of {R} repeats, {jax.devices()[0].platform}")

    print("\n1-2. one SQP-ILC iteration (policy.step) vs OSQP through CasADi on the same QP")
    print("   rel. diff = max|x_osqp - x_ours| / max|x_ours|; err = the same against Clarabel at 1e-12")
    print("   (over the QPs of the first 3 iterations; err skips QPs where Clarabel gave up, -inf if all)")
    print(f"{'model':<28}{'jaxilc step [ms]':>18}{'qp iters':>10}{'CasADi+OSQP [ms]':>19}{'ratio':>8}"
          f"{'rel. diff':>11}{'err ours':>11}{'err osqp':>11}  osqp status")
    summary = {}
    for name, model, jac in [
        ("linear (constant F)", linear, (lambda F: (lambda u: F))(jaxilc.model_jacobian(linear, u0))),
        ("linear (jacfwd each step)", linear, "fwd"),
        ("nonlinear (F changes)", nonlinear, "fwd"),
    ]:
        policy = jaxilc.SQPILC(problem, model, jacobian=jac, solver=jaxilc.QPSolver(eps_abs=EPS))
        pairs = states_along_a_run(policy, plant, u0, 3)
        times, iters = [], []
        for state, y in pairs:
            times.append(median_time(lambda: policy.step(state, y), R))
            iters.append(int(policy.step(state, y)[1].qp_iterations))
        cas = bench_casadi(policy, pairs, max(3, R // 5))
        t_ours, t_cas = statistics.median(times), statistics.median([c[0] for c in cas])
        err_osqp, err_ours, diff = (np.nanmax([c[i] for c in cas] + [-np.inf]) for i in (1, 2, 3))
        summary[name] = (t_ours, t_cas)
        print(f"{name:<28}{1e3 * t_ours:18.2f}{statistics.median(iters):10.0f}{1e3 * t_cas:19.2f}"
              f"{t_cas / t_ours:8.1f}{diff:11.1e}{err_ours:11.1e}{err_osqp:11.1e}  "
              f"{', '.join(sorted({c[4] for c in cas}))}")

    print("\n3. variants (nonlinear model, median over the QPs of the first 3 iterations)")
    # name: (policy options, repeats); the unscaled solve is slow, so it is timed once
    variants = {
        "condensed, scaled (default)": ({}, R),
        "full form (paper's variables)": (dict(formulation="full"), R),
        "condensed, no Ruiz scaling": (dict(solver=jaxilc.QPSolver(scaling=False, max_iter=2000)), 1),
        "condensed, warm start": (dict(solver=jaxilc.QPSolver(warm_start=True)), R),
        "condensed, eps_abs 1e-9": (dict(solver=jaxilc.QPSolver(eps_abs=1e-9)), R),
        "condensed, jacrev": (dict(jacobian="rev"), R),
        "condensed, qpsolvers 'proxqp'": (dict(solver=jaxilc.QPSolver(backend="proxqp")), R),
    }
    base = None
    for name, (kw, reps) in variants.items():
        policy = jaxilc.SQPILC(problem, nonlinear, **kw)
        pairs = states_along_a_run(policy, plant, u0, 3 if reps > 1 else 1)
        t = statistics.median(median_time(lambda: policy.step(s, y), reps) for s, y in pairs)
        infos = [policy.step(s, y)[1] for s, y in pairs]
        it = statistics.median(int(i.qp_iterations) for i in infos)
        status = ", ".join(sorted({jaxilc.Status(int(i.status)).name for i in infos}))
        base = base or t
        print(f"  {name:<34}{1e3 * t:9.2f} ms  {it:7.0f} qp iters  x{t / base:5.2f} of default  {status}")

    print("\n4. batched runs: 16 noise realizations x 10 iterations, nonlinear model")
    policy = jaxilc.SQPILC(problem, nonlinear, solver=jaxilc.QPSolver(eps_abs=EPS))
    one = jax.jit(lambda k: jaxilc.run(policy, plant, u0, 10, key=k, noise_std=1e-6).rms)
    keys = jax.random.split(jax.random.key(0), 16)
    batch = jax.jit(jax.vmap(lambda k: jaxilc.run(policy, plant, u0, 10, key=k, noise_std=1e-6).rms))
    t0 = time.perf_counter()
    jax.block_until_ready(one.lower(keys[0]).compile())
    compile_s = time.perf_counter() - t0
    t_seq = median_time(lambda: [one(k) for k in keys], max(1, R // 5))
    t_batch = median_time(lambda: batch(keys), max(1, R // 5))
    print(f"  compile time of run (K=10, jit): {compile_s:.2f} s")
    print(f"  16 sequential runs: {t_seq:.2f} s   one vmapped batch of 16: {t_batch:.2f} s   speed-up x{t_seq / t_batch:.2f}")

    print("\nsummary vs targets (<= 20 ms linear, <= 50 ms changing Jacobian, >= 10x CasADi+OSQP):")
    for name, (t, tc) in summary.items():
        print(f"  {name:<28} {1e3 * t:7.2f} ms   x{tc / t:6.1f} faster than CasADi+OSQP")


if __name__ == "__main__":
    main()
