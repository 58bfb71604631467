"""The ``jaxilc`` command line."""

from __future__ import annotations

import argparse


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def _nonnegative_float(text: str) -> float:
    value = float(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative number, got {text}")
    return value


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="jaxilc", description="SQP-based iterative learning control in JAX")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="a nonlinear 2-axis plant learning a figure-eight; prints rms per iteration")
    demo.add_argument("--iterations", type=_positive_int, default=10, help="ILC iterations (default 10)")
    demo.add_argument("--noise-std", type=_nonnegative_float, default=1e-6, help="measurement noise std in metres (default 1e-6)")
    demo.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    args = parser.parse_args(argv)
    if args.command == "demo":
        from jaxilc import demo as demo_module

        demo_module.main(args.iterations, args.noise_std, args.seed)


if __name__ == "__main__":
    main()
