"""``python -m jaxilc.stage.train``: regenerate the shipped LM/NL1/NL2 weights from scratch."""

from __future__ import annotations

import argparse
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from jaxilc.stage._models import WEIGHTS_DIR, TrainingSettings

    defaults = TrainingSettings()
    parser.add_argument("--out", default=None, help=f"folder for the weights (default: the package's, {WEIGHTS_DIR})")
    parser.add_argument("--seed", type=int, default=defaults.seed, help=f"data and initialisation seed (default {defaults.seed})")
    parser.add_argument("--epochs", type=int, default=defaults.epochs, help=f"most epochs per NL model (default {defaults.epochs})")


def run(args: argparse.Namespace) -> None:
    from jaxilc.stage._models import TrainingSettings, sigma_table, train_models

    if args.epochs < 1:
        raise SystemExit("--epochs must be a positive integer")
    settings = TrainingSettings(seed=args.seed, epochs=args.epochs)
    start = time.perf_counter()
    train_models(args.out, settings)
    print(f"trained in {time.perf_counter() - start:.0f} s; weights in {args.out or 'the package'}")
    print_sigma_table(sigma_table(args.out, settings))


def print_sigma_table(sigma: dict) -> None:
    paper = {"lm": 236.4, "nl1": 16.50, "nl2": 11.27}
    print("prediction error sigma on held-out trajectories (acceleration <= 3 m/s^2)")
    print(f"  {'model':6s} {'jaxilc':>10s} {'paper':>10s}")
    for name, value in sigma.items():
        print(f"  {name.upper():6s} {value:8.2f} um {paper[name]:8.2f} um")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m jaxilc.stage.train", description=__doc__)
    add_arguments(parser)
    run(parser.parse_args(argv))


if __name__ == "__main__":
    main()
