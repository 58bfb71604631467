"""``python -m jaxilc.stage.train``: regenerate the shipped LM/NL1/NL2 weights from scratch."""

from __future__ import annotations

import argparse
import time

from jaxilc.stage._stages import STAGES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from jaxilc.stage._models import TrainingSettings
    from jaxilc.stage._stages import WEIGHTS_ROOT

    defaults = TrainingSettings()
    parser.add_argument("--stage", choices=STAGES, default="precision",
                        help="the stage whose identification data the models learn (default precision)")
    parser.add_argument("--out", default=None,
                        help=f"folder for the weights (default: the package's, {WEIGHTS_ROOT}/<stage>)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help=f"data and initialisation seed (default {defaults.seed})")
    parser.add_argument("--epochs", type=int, default=defaults.epochs, help=f"most epochs per NL model (default {defaults.epochs})")


def run(args: argparse.Namespace) -> None:
    from jaxilc.stage._models import TrainingSettings, sigma_table, train_models

    if args.epochs < 1:
        raise SystemExit("--epochs must be a positive integer")
    settings = TrainingSettings(seed=args.seed, epochs=args.epochs)
    start = time.perf_counter()
    train_models(args.out, settings, stage=args.stage)
    print(f"trained in {time.perf_counter() - start:.0f} s; weights in {args.out or 'the package'}")
    print_sigma_table(sigma_table(args.out, settings, stage=args.stage), args.stage)


def print_sigma_table(sigma: dict, stage: str = "precision") -> None:
    """σ per model and family (from :func:`jaxilc.stage.sigma_table`) beside the paper's."""
    from jaxilc.stage._data import FAMILIES, HELD_OUT

    paper = {"lm": 236.4, "nl1": 16.50, "nl2": 11.27}
    columns = [*FAMILIES, "trained", "held_out"]
    print(f"prediction error sigma (um) against the {stage} stage's machine, fresh trajectories "
          "(acceleration <= 3 m/s^2);")
    print(f"held out of training: {', '.join(HELD_OUT)}")
    print(f"  {'model':6s}" + "".join(f"{c[:14]:>15s}" for c in columns) + f"{'paper':>9s}")
    for name, row in sigma.items():
        print(f"  {name.upper():6s}" + "".join(f"{row[c]:15.2f}" for c in columns) + f"{paper[name]:9.2f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m jaxilc.stage.train", description=__doc__)
    add_arguments(parser)
    run(parser.parse_args(argv))


if __name__ == "__main__":
    main()
