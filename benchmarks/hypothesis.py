"""The paper's hypothesis on a stage, and how its verdict moves with η0, the noise and the machine.

Run: ``python benchmarks/hypothesis.py [--stage hammerstein] [--cases TRUTH,ETA0,NOISE ...]
[--starts KIND ...] [--realizations 20] [--iterations 50]``

For each case and start, the LM and NL1 studies of ``jaxilc reproduce`` (:func:`jaxilc.stage.study`
with the full run's settings, c = 0.5, and the case's machine, η0 and measurement noise), judged by :func:`jaxilc.stage.hypothesis`: NL1's derivatives
converge faster (its median within 5 % of the better final value two or more iterations
earlier) or lower (by 5 %, the 5–95 % bands apart) than LM's. Prints a markdown table, one
row per case, stamped with the command, the machine and the date.
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import os
import platform
import sys
import time

import jaxilc
from jaxilc import stage

CASES = ("nl2,0.3,5e-6", "nl2,0.3,1e-6", "nl2,0.3,20e-6", "nl2,1,5e-6", "stage,0.3,5e-6", "stage,1,5e-6")


def _case(text: str):
    truth, eta0, noise = text.split(",")
    return truth, float(eta0), float(noise)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", choices=stage.STAGES, default="hammerstein")
    parser.add_argument("--cases", nargs="+", type=_case, default=[_case(c) for c in CASES],
                        metavar="TRUTH,ETA0,NOISE", help=f"machine, first step size, noise std in m (default {' '.join(CASES)})")
    parser.add_argument("--starts", nargs="+", choices=stage.INITIAL_INPUTS, default=list(stage.INITIAL_INPUTS))
    parser.add_argument("--realizations", type=int, default=stage.FULL.realizations)
    parser.add_argument("--iterations", type=int, default=stage.FULL.iterations)
    args = parser.parse_args()
    print(f"`python benchmarks/{os.path.basename(__file__)} {' '.join(sys.argv[1:])}`; {platform.node()}, "
          f"{os.cpu_count()} cores; {datetime.date.today()}; {args.realizations} realizations, {args.iterations} "
          f"iterations, c = {stage.FULL.c}, {args.stage} stage\n")
    print("| machine | η0 | noise (µm) | start | LM final (µm) | NL1 final (µm) | reach LM / NL1 | NL1 faster | "
          "NL1 lower | the hypothesis | rejected | seconds |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for (truth, eta0, noise), start in itertools.product(args.cases, args.starts):
        settings = stage.check_settings(stage.FULL._replace(stage=args.stage, truth=truth, eta0=eta0, noise_std=noise,
                                                            realizations=args.realizations,
                                                            iterations=args.iterations))
        t0 = time.perf_counter()
        runs = {name: stage.study(settings, name, start) for name in ("LM", "NL1")}
        seconds = time.perf_counter() - t0
        curves = {name: {"median": r.summary.median[0], "lo": r.summary.q05[0], "hi": r.summary.q95[0]}
                  for name, r in runs.items()}
        verdict = stage.hypothesis(curves)
        reach = ["never" if verdict["reach"][n] is None else verdict["reach"][n] for n in ("LM", "NL1")]
        rejected = sum(int(jaxilc.Status.rejected(r.result.status).sum()) for r in runs.values())
        print(f"| {truth.upper()} | {eta0:g} | {noise * 1e6:g} | {start.replace('_', '-')} | {curves['LM']['median'][-1] * 1e6:.2f} | "
              f"{curves['NL1']['median'][-1] * 1e6:.2f} | {reach[0]} / {reach[1]} | {'yes' if verdict['faster'] else 'no'} | "
              f"{'yes' if verdict['lower'] else 'no'} | {'holds' if verdict['holds'] else 'does not hold'} | {rejected} | "
              f"{seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
