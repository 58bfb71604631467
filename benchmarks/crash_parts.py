"""Where a full-step LM QP's time goes on the interior-point path: the crash start's
iterations and their factorisation, and the active-set finish from the rows it found.

Run: ``python benchmarks/crash_parts.py [--iteration 3] [--repeats 7]``

The QP is the letter's at iteration ``--iteration`` of a run under the defaults (NL2 as the
machine, LM derivatives with the kept set-up, η0 = 1, constant-velocity start, 5 µm noise).
Each part is jitted and timed alone (median of ``--repeats``); the figures say which part a
faster path has to remove (docs/benchmarks.md, "Where a step's time goes").
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
from bench_qp import along_a_run, median_time

import jaxilc
from jaxilc import _linalg, stage
from jaxilc._solver import _active_set, _interior_point
from jaxilc._solver._rows import Rows
from jaxilc._solver._slot_factor import keep_slots


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iteration", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    policy = jaxilc.SQPILC(stage.problem(), stage.load_model("lm"), jacobian=stage.load_jacobian("lm"),
                           constant_jacobian=True, step_size=jaxilc.power_decay(1.0, 0.5), feasible_start=False)
    u0 = stage.initial_input("constant_velocity")
    state, y = along_a_run(policy, stage.load_model("nl2"), u0, args.iteration, noise=stage.FULL.noise_std)[-1]
    qp, kept, bands = policy.build_subproblem(state, y)[0], state.solver.setup, policy._bands(u0.shape[1])
    n = qp.q.shape[0]
    ms = lambda f: f"{1e3 * median_time(f, args.repeats):.1f}"

    crash = jax.jit(lambda qp, kept, it: _interior_point.crash_start(qp, kept, bands, it), static_argnums=2)
    z0, taken = crash(qp, kept, _interior_point.ITERATIONS)
    every = _active_set.slots(n, z0.shape[0], n)
    finish = jax.jit(lambda qp, z0, kept: _active_set.solve(qp, z0, kept, jnp.ones((), bool), bands=bands,
                                                            max_active=every))
    from_multipliers = jax.jit(lambda z0, kept: _active_set._set_from_multipliers(
        Rows(qp.A, qp.C, kept.dense, bands), kept, z0, every))
    ws = from_multipliers(z0, kept)
    used = ws.idx >= 0
    NA = Rows(qp.A, qp.C, kept.dense, bands).normals(ws.idx, ws.side, kept.norms)
    *_, code, _, final = finish(qp, z0, kept)
    leaving = used & ~jnp.isin(ws.idx, final.idx)
    M = qp.P + jnp.eye(n)
    cholesky, cho_solve = jax.jit(_linalg.cholesky), jax.jit(_linalg.cho_solve)
    L = cholesky(M)
    product = jax.jit(lambda a: a @ a.T)
    refactor = jax.jit(lambda L, keep: keep_slots(L, keep, [(ws.idx, -1)]))
    rows = [
        ("QP", (f"n = {n}, {qp.C.shape[0]} rows; crash start {int(taken)} iterations, {int(jnp.sum(used))} rows "
                f"found, {int(jnp.sum(leaving))} leave in the finish, code {int(code)}")),
        ("crash start, 1 iteration", ms(lambda: crash(qp, kept, 1))),
        (f"crash start, {_interior_point.ITERATIONS} iterations", ms(lambda: crash(qp, kept, _interior_point.ITERATIONS))),
        (f"Cholesky {n} × {n}", ms(lambda: cholesky(M))),
        ("cho_solve", ms(lambda: cho_solve(L, qp.q))),
        ("active-set finish", ms(lambda: finish(qp, z0, kept))),
        ("  working set from the multipliers", ms(lambda: from_multipliers(z0, kept))),
        (f"  S = N_A Y ({NA.shape[0]} slots)", ms(lambda: product(NA))),
        ("  refactor after rows leave (keep_slots)", ms(lambda: refactor(ws.L, used & ~leaving))),
    ]
    print("| part | ms |\n|---|---:|")
    for name, value in rows:
        print(f"| {name} | {value} |")


if __name__ == "__main__":
    main()
