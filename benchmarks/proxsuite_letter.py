"""ProxSuite dense on the study's QPs: time, iterations and status per setting.

Run: ``python benchmarks/proxsuite_letter.py [--qps K] [--model nl1|lm]``

The letter (``jaxilc.stage.problem()``), NL2 as the machine, the model's derivatives, the
study's regime (η0 = 0.3, c = 0.5, 5 µm), the first ``K`` QPs from the constant-velocity
start (the same QPs as ``bench_qp.py``'s "NL1, constant velocity"), each solved cold
through ``jaxilc.qp.solve_qp`` (the path a policy with ``solver=`` takes) with
``QPSolver("proxsuite")``'s defaults (Ruiz scaling in JAX, eps 1e-12), with eps 1e-9, and
as ``bench_qp.py`` calls it (no scaling in JAX, ProxSuite's own preconditioner, eps 1e-9);
the error is the largest relative difference in x from Clarabel at 1e-12 (from the
active-set backend where Clarabel stops short of it). A first call
per setting compiles; the times are of a second call.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from bench_qp import ETA0, _np, along_a_run, clarabel

import jaxilc
from jaxilc import stage

jax.config.update("jax_enable_x64", True)

SETTINGS = {"QPSolver('proxsuite') defaults": jaxilc.QPSolver("proxsuite"),
            "eps 1e-9": jaxilc.QPSolver("proxsuite", eps_abs=1e-9),
            "eps 1e-9, ProxSuite's scaling (bench_qp)": jaxilc.QPSolver("proxsuite", eps_abs=1e-9, scaling=False)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--qps", type=int, default=2)
    parser.add_argument("--model", choices=("nl1", "lm"), default="nl1")
    args = parser.parse_args()
    policy = jaxilc.SQPILC(stage.problem(), stage.load_model(args.model), jacobian=stage.load_jacobian(args.model),
                           step_size=jaxilc.power_decay(ETA0, 0.5))
    for i, (state, y) in enumerate(along_a_run(policy, stage.load_model("nl2"), stage.initial_input("constant_velocity"),
                                               args.qps)):
        qp = _np(policy.build_subproblem(state, y)[0])
        ref, against = clarabel(qp), "Clarabel"
        qp = jax.tree_util.tree_map(jnp.asarray, qp)
        if ref is None:  # Clarabel stopped short of 1e-12: the active-set solver, exact to round-off
            ref, against = np.asarray(jaxilc.qp.solve_qp(qp, jaxilc.QPSolver("active_set", max_active=qp.q.shape[0]))[0].x), "active set"
        for label, cfg in SETTINGS.items():
            if i == 0:
                jaxilc.qp.solve_qp(qp, cfg)  # compile
            start = time.perf_counter()
            sol, status, iters = jaxilc.qp.solve_qp(qp, cfg)
            x = np.asarray(sol.x)
            seconds = time.perf_counter() - start
            err = np.abs(x - ref).max() / np.abs(ref).max()
            print(f"QP {i}: {label:42s} {seconds * 1e3:9.1f} ms, {int(iters):6d} iterations, "
                  f"{jaxilc.Status(int(status)).name}, err {err:.1e} (vs {against})", flush=True)


if __name__ == "__main__":
    main()
