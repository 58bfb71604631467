"""What the COVERAGE families buy: NL2's output acceleration on the study's inputs, and its σ
per family, shipped (trained with them) and trained without them.

Run: ``python benchmarks/nl2_coverage.py [--families F ...] [--stage precision] [--out DIR]
[--epochs E] [--realizations R]``

1. Trains LM and NL2 on ``--families`` (default :data:`jaxilc.stage.TRAINED`, the
   identification families without :data:`jaxilc.stage.COVERAGE`), the shipped settings
   otherwise, into ``--out`` (default a temporary folder; a folder that already holds
   ``nl2.npz`` is used as it is; the shipped NL1 is copied beside them). Nothing shipped
   changes.
2. Collects the study's inputs: the three initial inputs and every later iterate of the LM
   and NL1 studies from each (the shipped models, the shipped NL2 as the machine, the full
   run's settings with ``--realizations`` realizations).
3. Prints, per set of inputs, the largest output acceleration ``max |∂²y| / dt²`` of the
   stage's machine, of the shipped NL2 and of the one trained on ``--families``, and σ per
   family of both NL2s against the machine.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from jaxilc import stage
from jaxilc.stage import _data, _models


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--families", nargs="+", default=list(_data.TRAINED),
                        choices=_data.FAMILIES + _data.COVERAGE)
    parser.add_argument("--stage", choices=stage.STAGES, default="precision")
    parser.add_argument("--out", default=None, help="folder of the weights trained on --families (default: a temporary one)")
    parser.add_argument("--epochs", type=int, default=_models.DEFAULT_TRAINING.epochs)
    parser.add_argument("--realizations", type=int, default=2)
    args = parser.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix="nl2_coverage_"))
    settings = _models.DEFAULT_TRAINING._replace(families=tuple(args.families), epochs=args.epochs)
    t0 = time.perf_counter()
    if not (out / "nl2.npz").exists():
        _models.train_models(out, settings, progress=False, stage=args.stage, names=("lm", "nl2"))
        print(f"trained LM and NL2 on {', '.join(args.families)} in {time.perf_counter() - t0:.0f} s; weights in {out}")
    if not (out / "nl1.npz").exists():  # the folder's NL1 is the shipped one (sigma_table reads all three)
        shutil.copy(stage.weights_dir(args.stage) / "nl1.npz", out / "nl1.npz")

    study = stage.FULL._replace(stage=args.stage, realizations=args.realizations)
    inputs = {}
    for start in stage.INITIAL_INPUTS:
        inputs[f"{start} start"] = np.asarray(stage.initial_input(start, stage=args.stage))[None]
        for name in ("LM", "NL1"):
            u = np.asarray(stage.study(study, name, start).result.u[0, :, 1:])  # (R, K, N, 2), the start left out
            inputs[f"{name} iterates from {start}"] = u.reshape(-1, *u.shape[-2:])
    machines = {"machine": stage.plant(args.stage), "NL2 shipped": stage.load_model("nl2", stage=args.stage),
                "NL2 on --families": _models.load_model("nl2", out)}
    print(f"\nlargest output acceleration (m/s^2) on the study's inputs ({args.stage} stage, "
          f"{args.realizations} realizations, {study.iterations} iterations, eta0 = {study.eta0:g}):\n")
    print("| inputs | count | input | " + " | ".join(machines) + " |")
    print("|---|---|---|" + "---|" * len(machines))
    for label, u in inputs.items():
        accel = [float(_data.max_acceleration(jax.jit(jax.vmap(m))(u)).max()) for m in machines.values()]
        print(f"| {label} | {len(u)} | {float(_data.max_acceleration(u).max()):.2f} | "
              + " | ".join(f"{a:.2f}" for a in accel) + " |", flush=True)

    families = _data.FAMILIES + _data.COVERAGE
    shipped = _models.sigma_table(stage=args.stage, families=families)["nl2"]
    other = _models.sigma_table(out, settings, stage=args.stage, families=families)["nl2"]
    print("\nNL2's sigma (um) against the machine, fresh trajectories of each family:\n")
    print("| NL2 | " + " | ".join(families) + " |")
    print("|---|" + "---|" * len(families))
    for label, row in (("shipped", shipped), ("on " + " ".join(args.families), other)):
        print(f"| {label} | " + " | ".join(f"{row[f]:.2f}" for f in families) + " |")
    print(f"\n{time.perf_counter() - t0:.0f} s in all")


if __name__ == "__main__":
    main()
