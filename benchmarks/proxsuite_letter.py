"""ProxSuite dense on the study's NL1 QPs: time, iterations and status per setting.

Run: ``python benchmarks/proxsuite_letter.py [--qps K]``

The letter (``jaxilc.stage.problem()``), NL2 as the machine, NL1 derivatives, the study's
regime (η0 = 0.3, c = 0.5, 5 µm), the first ``K`` QPs from the constant-velocity start
(the same QPs as ``bench_qp.py``'s "NL1, constant velocity"), each solved by ProxSuite
dense cold with the settings ``bench_qp.py`` uses (eps 1e-9, no scaling), with scaling,
and with ``QPSolver("proxsuite")``'s defaults; the error is against Clarabel at 1e-12.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from bench_qp import ETA0, _np, along_a_run, clarabel

import jaxilc
from jaxilc import stage
from jaxilc._solver import _proxsuite

jax.config.update("jax_enable_x64", True)

SETTINGS = {"eps 1e-9, no scaling (bench_qp)": jaxilc.QPSolver("proxsuite", eps_abs=1e-9, scaling=False),
            "eps 1e-9, scaling": jaxilc.QPSolver("proxsuite", eps_abs=1e-9),
            "QPSolver('proxsuite') defaults": jaxilc.QPSolver("proxsuite")}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--qps", type=int, default=2)
    args = parser.parse_args()
    policy = jaxilc.SQPILC(stage.problem(), stage.load_model("nl1"), jacobian=stage.load_jacobian("nl1"),
                           step_size=jaxilc.power_decay(ETA0, 0.5))
    for i, (state, y) in enumerate(along_a_run(policy, stage.load_model("nl2"), stage.initial_input("constant_velocity"),
                                               args.qps)):
        qp = _np(policy.build_subproblem(state, y)[0])
        ref = clarabel(qp)
        for label, cfg in SETTINGS.items():
            cold = jaxilc.QPSolution(np.zeros_like(qp.q), qp.b, np.zeros_like(qp.l), np.zeros_like(qp.q))
            start = time.perf_counter()
            ((sol, status, iters),) = _proxsuite.solve([qp], [cold], cfg)
            seconds = time.perf_counter() - start
            err = np.abs(sol.x - ref).max() / np.abs(ref).max() if ref is not None else np.nan
            print(f"QP {i}: {label:34s} {seconds * 1e3:9.1f} ms, {iters:6d} iterations, "
                  f"{jaxilc.Status(int(status)).name}, err {err:.1e}", flush=True)


if __name__ == "__main__":
    main()
