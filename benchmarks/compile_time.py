"""How much of a jaxilc command is XLA compiling: JAX's trace, lowering and compile times
summed over the command, and its longest compiles.

Run: ``python benchmarks/compile_time.py [--top 5] -- COMMAND ...`` where ``COMMAND ...``
is what follows ``jaxilc`` (e.g. ``-- reproduce --out /tmp/q --quick``). The command runs
in this process under JAX's duration events and compile log (:mod:`compile_events`).
"""

from __future__ import annotations

import argparse

from compile_events import CompileEvents, describe

from jaxilc.cli import main as jaxilc_main


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--top", type=int, default=5)
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- and the jaxilc command")
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the jaxilc command after --")
    events = CompileEvents().start()
    jaxilc_main(command)
    print("\n" + describe(events.summary(args.top), f"jaxilc {' '.join(command)}"))


if __name__ == "__main__":
    main()
