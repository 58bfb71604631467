"""Per-iteration cost of SQP-ILC on real workloads, and the same QPs solved by other stacks.

Run: ``pip install -e ".[bench]" && python benchmarks/bench_qp.py [--repeats R] [--quick] [--skip SOLVER ...]``

Prints, all measured in this run (each timing: warm-up first, compiled, median of repeats):

1. The letter workload (``jaxilc.stage.problem()``, N = 314, NL2 as the machine, the
   study's step size and noise, ``stage.FULL``: η0 = 0.3, c = 0.5, 5 µm): LM (constant Jacobian, kept) and NL1 (new Jacobian each QP) derivatives, from
   the constant-velocity and the time-optimal starts, the QPs of the first 10 iterations.
   For each: ``policy.step`` split into Jacobian, QP build (with the factorisation for a
   changing Jacobian), solve and the rest; the same condensed QPs solved by CasADi + OSQP
   (sparse full form, the paper's stack), ProxSuite dense, OSQP with its factorisation kept
   (set up once, then ``update`` + warm start), DAQP kept as a model, PIQP dense, and the
   relative error ``max|Δu − Δu_ref| / max|Δu_ref|`` of each against Clarabel at 1e-12.
2. A second task: a rounded square traced at one speed whose acceleration and jerk limits
   bind (a = 5 m/s², j = 3000 m/s³ against the path's 6.6 and 2040; Ra = 1e-4; about 40–50
   active rows a lap), the nonlinear servo of ``jaxilc.demo`` as model (its Jacobian changes), at N = 157, 314,
   628 and 2000 (more laps), plus the linearised servo (constant Jacobian).
3. Batches and studies on the letter with LM: a vmapped batch of 16 runs against 16
   sequential runs, a 64-realization × 7-c × 50-iteration study, the compile time of
   ``run``, and the rms curve of a 20-iteration run against the ProxSuite path.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxilc
from jaxilc import stage
from jaxilc._qp import build_full
from jaxilc._solver import QPSolver, setup, solve_qp, solve_qp_from
from jaxilc.demo import servo_plant

EPS_OSQP = 1e-9
ETA0, NOISE = stage.FULL.eta0, stage.FULL.noise_std  # the study's regime
BIG = 1e20
FAST = QPSolver("active_set")  # what "jaxilc" means in the tables (the condensed-form default)


def median_time(fn, repeats: int) -> float:
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def along_a_run(policy, plant, u0, count, noise=NOISE, seed=0):
    """(state, y) at each of the first ``count`` iterations of a run (policy.step)."""
    key = jax.random.key(seed)
    measure = jax.jit(lambda u, k: plant(u) + noise * jax.random.normal(k, u.shape))
    y = measure(u0, key)
    state = policy.init(u0, y)
    out = []
    for i in range(count):
        out.append((state, y))
        state, _ = policy.step(state, y)
        y = measure(policy.input(state), jax.random.fold_in(key, i + 1))
    return out


# -- other stacks on the same QPs ------------------------------------------------------------

def _np(qp):
    return jaxilc.qp.QP(*(np.array(a, dtype=np.float64) for a in qp))  # writable copies


def casadi_osqp(policy, state, y, repeats):
    """The paper's stack: OSQP through casadi.conic on the sparse full form."""
    import casadi as ca
    from scipy import sparse

    def dm(M):
        S = sparse.csc_matrix(np.where(np.abs(M) > 0, M, 0.0))
        return ca.DM(ca.Sparsity(S.shape[0], S.shape[1], S.indptr.tolist(), S.indices.tolist()), S.data)

    F = policy._jacobian_at(state.u) if state.kept is None else state.kept.F
    R, _ = policy.problem.cost_hessian(state.u.shape[1])
    P, q, A, b, C, l, u, lb, ub = _np(build_full(policy.problem, state.u, state.p, y, F, R))
    h, a = dm(P), dm(np.vstack([A, C]))
    opts = {"osqp": {"eps_abs": EPS_OSQP, "eps_rel": EPS_OSQP, "max_iter": 200_000, "verbose": False,
                     "polish": True}, "error_on_fail": False}
    solver = ca.conic("S", "osqp", {"h": h.sparsity(), "a": a.sparsity()}, opts)
    args = {"h": h, "g": ca.DM(q), "a": a, "lba": ca.DM(np.concatenate([b, np.maximum(l, -BIG)])),
                "uba": ca.DM(np.concatenate([b, np.minimum(u, BIG)])),
                "lbx": ca.DM(np.maximum(lb, -BIG)), "ubx": ca.DM(np.minimum(ub, BIG))}
    t = median_time(lambda: solver(**args), repeats)
    return t, np.asarray(solver(**args)["x"]).ravel()[: state.u.size]


class KeptOSQP:
    """OSQP set up once on the condensed QP; then update (q, bounds; P and A values when
    they change) and solve, warm-started from the last solution."""

    def __init__(self):
        self.solver = None

    def __call__(self, qp, repeats, new_matrices):
        import osqp
        from scipy import sparse

        P, q, _, _, C, l, u, _, _ = qp
        l, u = np.maximum(l, -BIG), np.minimum(u, BIG)
        Pu = sparse.triu(sparse.csc_matrix(P), format="csc")
        Cs = sparse.csc_matrix(C)
        first = self.solver is None
        if first:
            self.solver = osqp.OSQP()
            self.solver.setup(Pu, q, Cs, l, u, eps_abs=EPS_OSQP, eps_rel=EPS_OSQP, max_iter=200_000,
                              polishing=True, verbose=False, warm_starting=True)

        def go():
            if new_matrices and not first:
                self.solver.update(q=q, l=l, u=u, Px=Pu.data, Ax=Cs.data)
            else:
                self.solver.update(q=q, l=l, u=u)
            return self.solver.solve()

        t = median_time(go, repeats)
        return t, np.asarray(go().x)


class KeptDAQP:
    """DAQP kept as a model: set up on the first QP, then update and solve (hot-started
    from the last working set)."""

    def __init__(self):
        self.model = None

    def __call__(self, qp, repeats, new_matrices):
        import daqp

        P, q, _, _, C, l, u, _, _ = qp
        lo, hi = np.maximum(l, -1e30), np.minimum(u, 1e30)
        sense = np.zeros(len(lo), dtype=np.int32)
        if self.model is None:
            self.model = daqp.Model()
            self.model.setup(P, q, C, hi, lo, sense)

        def go():
            if new_matrices:
                self.model.update(H=P, f=q, A=C, bupper=hi, blower=lo)
            else:
                self.model.update(f=q, bupper=hi, blower=lo)
            return self.model.solve()

        t = median_time(go, repeats)
        return t, np.asarray(go()[0])


def proxsuite_dense(qp, repeats):
    """The reference backend as ``solve_qp`` runs it: Ruiz scaling in JAX, eps 1e-12, cold
    (ProxSuite's own preconditioner on the raw QP at eps 1e-9 reaches MAX_ITER on NL1's
    letter QPs: ``proxsuite_letter.py``)."""
    qp = jax.tree_util.tree_map(jnp.asarray, qp)
    solve = lambda: solve_qp(qp, QPSolver("proxsuite"))[0].x.block_until_ready()
    t = median_time(solve, repeats)
    return t, np.asarray(solve())


def piqp_dense(qp, repeats):
    import qpsolvers

    P, q, _, _, C, l, u, _, _ = qp
    up, dn = np.isfinite(u), np.isfinite(l)
    G, h = np.vstack([C[up], -C[dn]]), np.concatenate([u[up], -l[dn]])
    t = median_time(lambda: qpsolvers.solve_qp(P, q, G, h, solver="piqp", backend="dense"), repeats)
    return t, np.asarray(qpsolvers.solve_qp(P, q, G, h, solver="piqp", backend="dense"))


def clarabel(qp):
    sol, status, _ = solve_qp(jax.tree_util.tree_map(jnp.asarray, qp),
                              QPSolver("clarabel", eps_abs=1e-12, scaling=False))
    return np.asarray(sol.x) if int(status) == 0 else None


# -- jaxilc's own step, split ------------------------------------------------------------

def jaxilc_split(policy, state, y, repeats):
    """Times of policy.step and of its parts: Jacobian, QP build (+ set-up), solve."""
    kept = state.kept
    bands = policy._bands(state.u.shape[1])
    if kept is None:
        jac = jax.jit(lambda u: policy._jacobian_at(u))  # a closure: jit cannot hash the policy as a static self
        t_jac = median_time(lambda: jac(state.u), repeats)
    else:
        t_jac = 0.0

    def build(s, y):
        qp, _ = policy.build_subproblem(s, y)
        solver = s.solver
        if solver is not None and solver.setup is None:  # set up here, as the solve would
            solver = solver._replace(setup=setup(qp, bands))
        return qp, solver

    build = jax.jit(build)
    t_build = median_time(lambda: build(state, y), repeats)
    qp, solver_state = build(state, y)
    warm = policy._warm(state, state.u.size)
    solve = jax.jit(lambda qp, w, s: solve_qp_from(qp, policy.solver, w, state=s, bands=bands)[:3])
    t_solve = median_time(lambda: solve(qp, warm, solver_state), repeats)
    t_step = median_time(lambda: policy.step(state, y), repeats)
    sol, status, iters = solve(qp, warm, solver_state)
    active = int(np.sum(np.abs(np.concatenate([np.asarray(sol.z), np.asarray(sol.z_box)])) > 0))
    return {"step": t_step, "jac": t_jac, "build": t_build, "solve": t_solve, "iters": int(iters),
                "status": int(status), "active": active, "qp": _np(qp), "x": np.asarray(sol.x)}


def workload(name, policy, plant, u0, iterations, repeats, others=True, piqp_count=2, new_matrices=False,
             skip=frozenset()):
    pairs = along_a_run(policy, plant, u0, iterations)
    rows = {k: [] for k in ("jaxilc", "CasADi+OSQP", "ProxSuite dense", "OSQP kept", "DAQP kept", "PIQP dense")}
    errs = {k: [] for k in rows}
    split = []
    osqp_kept, daqp_kept = KeptOSQP(), KeptDAQP()
    for i, (state, y) in enumerate(pairs):
        s = jaxilc_split(policy, state, y, repeats)
        split.append(s)
        qp = s["qp"]
        ref = clarabel(qp) if others else None
        results = {"jaxilc": (s["step"], s["x"])}
        if others:
            few = max(1, repeats // 3)
            solvers = [("CasADi", "CasADi+OSQP", casadi_osqp, (policy, state, y, few)),
                       ("ProxSuite", "ProxSuite dense", proxsuite_dense, (qp, few)),
                       ("OSQP", "OSQP kept", osqp_kept, (qp, few, new_matrices)),
                       ("DAQP", "DAQP kept", daqp_kept, (qp, repeats, new_matrices))]
            if i < piqp_count:
                solvers.append(("PIQP", "PIQP dense", piqp_dense, (qp, 1)))
            for short, k, solve, solve_args in solvers:
                if short not in skip:
                    results[k] = solve(*solve_args)
        for k, (t, x) in results.items():
            rows[k].append(t)
            errs[k].append(np.nan if ref is None else np.abs(x - ref).max() / np.abs(ref).max())
    med = lambda v: statistics.median(v) if v else float("nan")
    base = med(rows["CasADi+OSQP"])
    print(f"\n{name}: {len(pairs)} QPs")
    print(f"  {'solver':<18}{'median [ms]':>12}{'min–max [ms]':>18}{'CasADi+OSQP / it':>18}{'max err':>10}")
    for k, v in rows.items():
        if not v:
            continue
        e = np.nanmax(errs[k]) if not np.all(np.isnan(errs[k])) else float("nan")
        print(f"  {k:<18}{1e3 * med(v):12.2f}{1e3 * min(v):9.2f}–{1e3 * max(v):<8.2f}"
              f"{base / med(v):18.1f}{e:10.1e}")
    parts = {p: med([s[p] for s in split]) for p in ("step", "jac", "build", "solve")}
    rest = parts["step"] - parts["jac"] - parts["build"] - parts["solve"]
    print(f"  jaxilc step split (medians): Jacobian {1e3 * parts['jac']:.2f}, QP build"
          f"{'' if policy.constant_jacobian else ' + set-up'} {1e3 * parts['build']:.2f}, solve "
          f"{1e3 * parts['solve']:.2f}, rest {1e3 * rest:.2f} ms; active-set iterations "
          f"{[s['iters'] for s in split]}; active rows {[s['active'] for s in split]}; "
          f"statuses {sorted({s['status'] for s in split})}")
    return parts["step"], base


def rounded_square(n, lap=157, side=0.006, radius=0.0005):
    """A rounded square traced at one path speed, one lap per ``lap`` samples."""
    straight = side - 2 * radius
    segs = []
    for k in range(4):
        segs += [("line", straight), ("arc", 0.5 * np.pi * radius)]
    perimeter = sum(length for _, length in segs)
    s = (np.arange(n) % lap) / lap * perimeter
    pts = np.zeros((n, 2))
    corners = [(1, 1), (-1, 1), (-1, -1), (1, -1)]
    for i, si in enumerate(s):
        pos, k = si, 0
        while pos > segs[k][1]:
            pos -= segs[k][1]
            k += 1
        side_k = k // 2
        cx, cy = corners[side_k]
        c = np.array([cx, cy]) * (side / 2 - radius)
        ang0 = np.pi / 2 * (side_k + 0)  # start angle of the arc after side k
        if segs[k][0] == "line":
            start = np.array([[1, -1], [1, 1], [-1, 1], [-1, -1]][side_k]) * (side / 2 - radius)
            start = start + radius * np.array([np.cos(ang0), np.sin(ang0)])
            direction = np.array([-np.sin(ang0), np.cos(ang0)])
            pts[i] = start + pos * direction
        else:
            a = ang0 + pos / radius
            pts[i] = c + radius * np.array([np.cos(a), np.sin(a)])
    return jnp.asarray(pts)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--quick", action="store_true", help="3 iterations per workload, no N = 2000")
    parser.add_argument("--skip", nargs="+", default=[], choices=("CasADi", "ProxSuite", "OSQP", "DAQP", "PIQP"),
                        help="comparison solvers to leave out (each is named in the output as skipped)")
    args = parser.parse_args()
    skip = frozenset(args.skip)
    R, K = args.repeats, (3 if args.quick else 10)
    print(f"jaxilc {jaxilc.__version__}, {jax.devices()[0].platform}, median of {R} repeats; "
          f"jaxilc = {FAST.backend!r}; OSQP eps {EPS_OSQP:g} + polish; "
          "errors vs Clarabel at 1e-12" + (f"; skipped: {', '.join(sorted(skip))}" if skip else ""))

    prob = stage.problem()
    nl2, lm, nl1 = stage.load_model("nl2"), stage.load_model("lm"), stage.load_model("nl1")
    models = {"LM": (lm, {"jacobian": stage.load_jacobian("lm"), "constant_jacobian": True}),
              "NL1": (nl1, {"jacobian": stage.load_jacobian("nl1"), "window": stage.WINDOWS["nl1"]})}
    summary = {}
    print("\n1. the letter (N = 314), NL2 as the machine")
    for start in ("constant_velocity", "time_optimal"):
        u0 = stage.initial_input(start)
        for name, (model, kw) in models.items():
            policy = jaxilc.SQPILC(prob, model, step_size=jaxilc.power_decay(ETA0, 0.5), solver=FAST, **kw)
            summary[name, start] = workload(f"{name}, {start} start", policy, nl2, u0, K, R,
                                            new_matrices=name != "LM", skip=skip)

    print("\n2. rounded square at one speed, servo plant, binding a/j limits; the nonlinear model's "
          "Jacobian changes")
    plant = servo_plant(stage.DT)
    nonlinear = servo_plant(stage.DT, friction=0.3, coupling=0.01)
    linear = servo_plant(stage.DT, friction=0.0, coupling=0.01)
    growth = {}
    for n in (157, 314, 628) + (() if args.quick else (2000,)):
        target = rounded_square(n)
        sq = jaxilc.TrackingProblem(target, stage.DT, Qa=1e6, Ra=1e-4, v_max=2.0, a_max=5.0,
                                    j_max=3000.0, workspace=(-0.01, 0.01))
        big = n > 700
        for name, model, kw in (("nonlinear", nonlinear, {}), ("linear", linear, {"constant_jacobian": True})):
            policy = jaxilc.SQPILC(sq, model, step_size=jaxilc.power_decay(1.0, 0.5), solver=FAST, **kw)
            growth[name, n] = workload(f"square, {name} model, N = {n}", policy, plant, target,
                                       2 if big else K, 1 if big else R, others=not big and n <= 314 or
                                       (n == 628 and not args.quick), piqp_count=1 if n <= 314 else 0,
                                       new_matrices=name == "nonlinear", skip=skip)[0]
    for name in ("nonlinear", "linear"):
        if (name, 628) in growth:
            print(f"  {name}: N = 628 costs {growth[name, 628] / growth[name, 314]:.1f}x N = 314"
                  + (f"; N = 2000: {growth[name, 2000]:.2f} s per iteration" if (name, 2000) in growth else ""))

    print("\n3. batches and studies on the letter, LM derivatives, NL2 as the machine")
    u0 = stage.initial_input("constant_velocity")
    policy = jaxilc.SQPILC(prob, lm, step_size=jaxilc.power_decay(ETA0, 0.5), solver=FAST, **models["LM"][1])
    one = jax.jit(lambda k: jaxilc.run(policy, nl2, u0, 10, key=k, noise_std=NOISE).rms)
    keys = jax.random.split(jax.random.key(0), 16)
    t0 = time.perf_counter()
    jax.block_until_ready(one.lower(keys[0]).compile())
    print(f"  compile time of run (K = 10, jit): {time.perf_counter() - t0:.2f} s")
    batch = jax.jit(jax.vmap(lambda k: jaxilc.run(policy, nl2, u0, 10, key=k, noise_std=NOISE).rms))
    t_seq = median_time(lambda: [one(k) for k in keys], 3)
    t_batch = median_time(lambda: batch(keys), 3)
    print(f"  16 sequential runs of 10 iterations: {t_seq:.2f} s; one vmapped batch of 16: {t_batch:.2f} s;"
          f" speed-up x{t_seq / t_batch:.2f}")
    ref = jaxilc.SQPILC(prob, lm, step_size=jaxilc.power_decay(ETA0, 0.5), solver="proxsuite", **models["LM"][1])
    curves = [np.asarray(jaxilc.run(p, nl2, u0, 20, key=keys[0], noise_std=NOISE).rms) for p in (policy, ref)]
    print(f"  rms curve of a 20-iteration run vs the ProxSuite path: max relative difference "
          f"{np.max(np.abs(curves[0] - curves[1]) / curves[1]):.1e}")
    realizations, cs, iters = (8, [0.5], 10) if args.quick else (64, [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.9], 50)
    t0 = time.perf_counter()
    res = jaxilc.study(policy, nl2, u0, iterations=iters, realizations=realizations,
                       over=(lambda p: p.step_size.c, np.asarray(cs)))
    t_study = time.perf_counter() - t0
    print(f"  study {realizations} realizations x {len(cs)} c x {iters} iterations (compile included): "
          f"{t_study:.1f} s; statuses {sorted(set(np.asarray(res.result.status).ravel().tolist()))}")

    print("\nsummary (constant-velocity start, median of the first iterations):")
    for name in ("LM", "NL1"):
        t, base = summary[name, "constant_velocity"]
        print(f"  {name}: {1e3 * t:.2f} ms per iteration, x{base / t:.0f} CasADi+OSQP")


if __name__ == "__main__":
    main()


def long_trial(n):
    """The long-trial task: ``(problem, machine, {name: (model, constant_jacobian)})`` for a
    rounded square of ``n`` samples traced at one speed whose acceleration and jerk limits
    bind, the demo's servo as the machine, its friction model (a changing Jacobian) or its
    frictionless linearisation (a constant one)."""
    problem = jaxilc.TrackingProblem(rounded_square(n), stage.DT, Qa=1e6, Ra=1e-4, v_max=2.0, a_max=5.0,
                                     j_max=3000.0, workspace=(-0.01, 0.01))
    models = {"changing Jacobian": (servo_plant(stage.DT, friction=0.3, coupling=0.01), False),
              "constant Jacobian": (servo_plant(stage.DT, friction=0.0, coupling=0.01), True)}
    return problem, servo_plant(stage.DT), models

