"""The paper's regime, inferred: the study under every η0 × noise level (and on other
letters), the regime's signs and every finding's verdict per run.

Run: ``python benchmarks/regime_sweep.py [--realizations R] [--iterations K] [--sweep-eta0 E ...]
[--sweep-noise S ...] [--c-grid C ...] [--max-active M] [--width B] [--letters]``

The paper gives neither the first step size η0 nor the noise level. Its figures imply a
regime: convergence over tens of iterations (it shows 10 and 50), differences between the
step-size exponents c visible after 10 and after 50 iterations, and small c paying for its
fast start with a worse steady state (noise). For each η0 in {0.1, 0.3, 1} and noise σ in
{1, 5, 10} µm this script runs the whole study (:func:`jaxilc.stage.run_studies`, NL2 as
the machine) and prints, per run:

- ``settle``: the first iteration from which LM's median rms (time-optimal start, c = 0.5)
  stays within 10 % of its final value (tens: 10 ≤ settle ≤ K);
- ``c@10``, ``c@K``: the spread of the median rms over the c grid after 10 and K
  iterations, (max − min) / min (visible: 5 % or more);
- ``small c``: the median rms after K iterations at the smallest c over that at c = 0.5
  (above 1: small c hurts the steady state);
- every finding of :func:`jaxilc.stage.findings`: ``Y`` reproduced, ``-`` not.

``--sweep-noise`` (µm), ``--c-grid`` and ``--max-active`` (the active-set solver's slots;
``628``: all of them, which η0 = 1 needs: see docs/reproduction.md) make a smaller or a
solvable sweep; ``--width 1`` runs each study's members one at a time (cheaper where
the QPs have hundreds of active rows, as at η0 = 1). With ``--letters`` it then runs the chosen regime (``--eta0``, ``--noise``) on the other
letters of the floor ablation: the 9 x 15 mm letter with sharp corners and at half size.
Every row is one ``jaxilc reproduce`` run's numbers (``--eta0 --noise-std --scale
--rounding --realizations --iterations``); the letters' rows give the active-set solver all
its slots (``--max-active 628``: with the default ones LM's QPs on these letters have too
many active rows and its steps are rejected).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from jaxilc import stage
from jaxilc.stage._paper import COMPARE_C

SHORT = ("same order", "LM lower", "LM faster", "init matters", "c 0.3-0.6")


def judge(settings: stage.Settings) -> dict:
    """The study under ``settings``: the regime's signs and the findings' verdicts."""
    studies = stage.run_studies(settings, progress=False)
    runs = studies.runs
    K = settings.iterations
    k_first = min(10, K)
    grid = runs["c_grid", "LM", "time_optimal"]
    c = np.asarray(grid.values)
    median = grid.summary.median  # (C, K+1)
    mid = int(np.argmin(np.abs(c - settings.c)))
    curve = median[mid]
    within = np.abs(curve - curve[-1]) <= 0.1 * curve[-1]
    settle = int(np.argmax([within[k:].all() for k in range(K + 1)]))
    in_grid = np.array([any(np.isclose(ci, settings.c_grid)) for ci in c])
    spread = {k: float(np.ptp(median[in_grid, k]) / median[in_grid, k].min()) for k in (k_first, K)}
    small = float(median[in_grid][0, K] / median[mid, K])
    curves = {name: {"median": runs["init_xi", name, "constant_velocity"].summary.median[0],
                     "lo": runs["init_xi", name, "constant_velocity"].summary.q05[0],
                     "hi": runs["init_xi", name, "constant_velocity"].summary.q95[0]} for name in ("LM", "NL1")}
    finals = {"constant_velocity": curves["LM"]["median"][-1],
              **{kind: runs["inits", "LM", kind].summary.median[0, -1] for kind in ("time_optimal", "refined")}}
    spreads = {"constant_velocity": (curves["LM"]["lo"][-1], curves["LM"]["hi"][-1]),
               **{kind: (runs["inits", "LM", kind].summary.q05[0, -1], runs["inits", "LM", kind].summary.q95[0, -1])
                  for kind in ("time_optimal", "refined")}}
    medians = {"c": c[in_grid], "first": median[in_grid, k_first], "k_first": k_first,
               "last": median[in_grid, K], "k_last": K}
    verdicts = [f["reproduced"] for f in stage.findings(curves, finals, spreads, medians)]
    return {"settle": settle, "spread": spread, "small": small, "verdicts": verdicts,
            "lm_final": float(curves["LM"]["median"][-1]), "nl1_final": float(curves["NL1"]["median"][-1]),
            "seconds": sum(studies.timings.values())}


def row(label: str, r: dict, K: int) -> str:
    return (f"{label:34s} {r['settle']:6d} {100 * r['spread'][min(10, K)]:6.1f}% {100 * r['spread'][K]:6.1f}% "
            f"{r['small']:7.3f} {r['lm_final'] * 1e6:8.2f} {r['nl1_final'] * 1e6:8.2f}  "
            + " ".join(f"{'Y' if v else '-':>{len(s)}s}" for v, s in zip(r["verdicts"], SHORT))
            + f"  {r['seconds']:5.0f} s")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--realizations", type=int, default=8)
    parser.add_argument("--iterations", type=int, default=50)
    parser.add_argument("--letters", action="store_true", help="also run the chosen regime on the other letters")
    parser.add_argument("--only-letters", action="store_true", help="only the letters")
    parser.add_argument("--eta0", type=float, default=stage.FULL.eta0, help="the chosen regime's eta0")
    parser.add_argument("--sweep-eta0", type=float, nargs="+", default=[0.1, 0.3, 1.0],
                        help="the eta0 values of the sweep (default 0.1 0.3 1)")
    parser.add_argument("--sweep-noise", type=float, nargs="+", default=[1.0, 5.0, 10.0],
                        help="the noise levels of the sweep, um (default 1 5 10)")
    parser.add_argument("--c-grid", type=float, nargs="+", default=list(stage.FULL.c_grid),
                        help="the exponents of the c grid (COMPARE_C are always added)")
    parser.add_argument("--max-active", type=int, default=None, help="the active-set solver's slots in the sweep")
    parser.add_argument("--width", type=int, default=None, help="members of a study run at once in the sweep")
    parser.add_argument("--noise", type=float, default=stage.FULL.noise_std * 1e6, help="the chosen noise, um")
    args = parser.parse_args()
    K = args.iterations
    base = stage.FULL._replace(realizations=args.realizations, iterations=K,
                               c_grid=tuple(sorted({*args.c_grid, *COMPARE_C})))
    header = (f"{'run':34s} {'settle':>6s} {'c@10':>7s} {'c@' + str(K):>7s} {'small c':>7s} {'LM (um)':>8s} "
              f"{'NL1 (um)':>8s}  " + " ".join(SHORT))
    print(f"NL2 as the machine, R = {args.realizations}, K = {K}, c grid {list(base.c_grid)}; "
          "LM / NL1: final median rms from the constant-velocity start")
    print(header)
    start = time.perf_counter()
    if not args.only_letters:
        for eta0 in args.sweep_eta0:
            for noise in args.sweep_noise:
                r = judge(base._replace(eta0=eta0, noise_std=noise * 1e-6, max_active=args.max_active,
                                         width=args.width))
                print(row(f"eta0 {eta0:g}, noise {noise:g} um", r, K), flush=True)
    if args.letters or args.only_letters:
        chosen = base._replace(eta0=args.eta0, noise_std=args.noise * 1e-6)
        for label, scale, rounding in (("9 x 15 mm, sharp corners", 1.0, 0.0),
                                       ("4.5 x 7.5 mm, sharp corners", 0.5, 0.0),
                                       ("9 x 15 mm, rounding 8", 1.0, 8.0)):
            r = judge(chosen._replace(scale=scale, rounding=rounding, max_active=2 * 314, width=args.width))
            print(row(f"{label} (eta0 {args.eta0:g}, {args.noise:g} um)", r, K), flush=True)
    print(f"total {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
