"""The ``jaxilc`` command line."""

from __future__ import annotations

import argparse


def _add_reproduce(sub) -> None:
    from jaxilc.reproduce import FULL, QUICK, STAGES, TRUTHS

    p = sub.add_parser(
        "reproduce",
        help="run the paper's study on the precision-stage case study; write figures and results.json",
        description="Run the paper's study (NL2 or the stage simulator as the machine, LM or NL1 "
        "derivatives) and write one PNG per paper figure and results.json to --out.",
    )
    p.add_argument("--out", required=True, help="folder for the figures and results.json")
    p.add_argument("--quick", action="store_true",
                   help=f"small run ({QUICK.realizations} realizations, {QUICK.iterations} iterations, "
                   f"c grid {list(QUICK.c_grid)}; the run prints its own time)")
    p.add_argument("--realizations", type=int, default=None,
                   help=f"noise realizations per study (default {FULL.realizations}, --quick {QUICK.realizations})")
    p.add_argument("--iterations", type=int, default=None,
                   help=f"ILC iterations per run (default {FULL.iterations}, --quick {QUICK.iterations})")
    p.add_argument("--truth", choices=TRUTHS, default="nl2",
                   help="the machine: the NL2 model as in the paper (default) or the stage's own machine 'stage' "
                   "(for the precision stage, the physics simulator)")
    p.add_argument("--stage", choices=STAGES, default=FULL.stage,
                   help=f"the stage whose models (and machine) the study uses (default {FULL.stage}; 'hammerstein': "
                   "the stage on which NL1 is 7.5 times better than LM, for the paper's hypothesis)")
    p.add_argument("--noise-std", type=float, default=FULL.noise_std,
                   help=f"measurement noise std per sample and axis, metres (default {FULL.noise_std:g})")
    p.add_argument("--eta0", type=float, default=FULL.eta0,
                   help=f"first step size eta0 of every schedule, eta_k = eta0 k^-c (default {FULL.eta0:g})")
    p.add_argument("--c", type=float, default=FULL.c,
                   help=f"step-size exponent of the comparison studies, eta_k = eta0 k^-c (default {FULL.c})")
    p.add_argument("--c-grid", type=float, nargs="+", default=None,
                   help=f"exponents of the rms-vs-c figure (default {' '.join(map(str, FULL.c_grid))}, "
                   f"--quick {' '.join(map(str, QUICK.c_grid))})")
    p.add_argument("--seed", type=int, default=FULL.seed, help=f"noise seed (default {FULL.seed})")
    p.add_argument("--scale", type=float, default=FULL.scale,
                   help=f"the letter's size relative to 9 x 15 mm (default {FULL.scale:g})")
    p.add_argument("--rounding", type=float, default=FULL.rounding,
                   help=f"the letter's corner rounding, samples of a Gaussian (default {FULL.rounding:g})")
    p.add_argument("--max-active", type=int, default=None,
                   help="slots of the hot-started active-set QP solve (default max(128, n/4); a QP with more active "
                   "rows goes to the interior-point path); a number given here rejects such QPs instead")
    p.add_argument("--width", type=int, default=None,
                   help="members (realizations x c) of each study run at once (default all); 1 runs them one by "
                   "one")
    p.add_argument("--force", action="store_true", help="overwrite results already in --out")


def _reproduce(args, parser) -> None:
    from pathlib import Path

    from jaxilc import reproduce as rep

    base = rep.QUICK if args.quick else rep.FULL
    settings = base._replace(
        realizations=base.realizations if args.realizations is None else args.realizations,
        iterations=base.iterations if args.iterations is None else args.iterations,
        truth=args.truth, stage=args.stage, noise_std=args.noise_std, eta0=args.eta0, c=args.c, seed=args.seed,
        scale=args.scale, rounding=args.rounding, max_active=args.max_active,
        width=args.width, c_grid=tuple(args.c_grid) if args.c_grid else base.c_grid)
    try:
        rep.check_settings(settings)
        rep.check_out(Path(args.out), args.force)
    except (ValueError, FileExistsError) as err:
        parser.error(str(err))
    rep.print_summary(rep.reproduce(args.out, settings, force=args.force))
    print(f"figures and results.json in {args.out}")


def _add_tune(sub) -> None:
    from jaxilc._tune import MEASURES
    from jaxilc.stage import TUNED, TuneSettings

    d = TuneSettings()
    p = sub.add_parser(
        "tune",
        help="tune SQP-ILC on the letter by gradient through the loop; compare with the paper's c and a grid",
        description="Tune SQP-ILC's step-size schedule or weights on the letter (NL2 as the machine, LM "
        "derivatives, time-optimal start) for the mean rms after --iterations (or its mean over the "
        "iterations), by gradient through the "
        "vmapped learning loop; spend the same experiments on a grid of c; compare all with the paper's "
        "c = 0.5 on held-out noise. Writes tune_history.png, tune_compare.png and tune.json to --out.",
    )
    p.add_argument("--out", required=True, help="folder for the figures and tune.json")
    p.add_argument("--tuned", choices=TUNED, default=d.tuned,
                   help=f"what to tune: eta0 and c, a free eta_1..eta_K, or Qa and Ra (default {d.tuned})")
    p.add_argument("--measure", choices=MEASURES, default=d.measure,
                   help="what to minimise: the rms after --iterations ('final', default) or its mean over "
                   "iterations 1..K ('area': fast early descent)")
    p.add_argument("--iterations", type=int, default=d.iterations, help=f"ILC iterations K (default {d.iterations})")
    p.add_argument("--steps", type=int, default=d.steps, help=f"tuning steps; also the grid's size (default {d.steps})")
    p.add_argument("--learning-rate", type=float, default=d.learning_rate,
                   help=f"Adam's learning rate on the free coordinates (default {d.learning_rate})")
    p.add_argument("--realizations", type=int, default=d.realizations,
                   help=f"training noise realizations per step (default {d.realizations})")
    p.add_argument("--held-out", type=int, default=d.held_out,
                   help=f"held-out noise realizations (default {d.held_out})")
    p.add_argument("--noise-std", type=float, default=d.noise_std,
                   help=f"measurement noise std per sample and axis, metres (default {d.noise_std:g})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"training noise seed (default {d.seed})")
    p.add_argument("--held-out-seed", type=int, default=d.held_out_seed,
                   help=f"held-out noise seed (default {d.held_out_seed})")
    p.add_argument("--force", action="store_true", help="overwrite a report already in --out")


def _tune(args, parser) -> None:
    from pathlib import Path

    from jaxilc import tune_letter
    from jaxilc.stage import TuneSettings, check_tune_settings

    settings = TuneSettings(tuned=args.tuned, measure=args.measure, iterations=args.iterations, steps=args.steps,
                            learning_rate=args.learning_rate, realizations=args.realizations,
                            held_out=args.held_out, noise_std=args.noise_std, seed=args.seed,
                            held_out_seed=args.held_out_seed)
    try:
        check_tune_settings(settings)
        tune_letter.check_out(Path(args.out), args.force)
    except (ValueError, FileExistsError) as err:
        parser.error(str(err))
    tune_letter.print_summary(tune_letter.report(args.out, settings, force=args.force))
    print(f"figures and tune.json in {args.out}")


def _add_loop(sub) -> None:
    from jaxilc.hardware_loop import FORMATS

    p = sub.add_parser(
        "loop",
        help="learn on a real machine through files: read y_K, write u_K+1, keep the state on disk",
        description="One trial at a time through a folder: the machine runs u_0000, u_0001, ... and writes "
        "each measurement as y_0000, y_0001, ... (write it under a temporary name and rename it); each "
        "measurement makes one policy step, which writes the next input and the state (state.npz, "
        "trials.csv) atomically. Killed at any moment, a rerun continues where it stopped, with the "
        "same bits.",
    )
    p.add_argument("--setup", required=True,
                   help="a Python file that defines `policy` (a jaxilc Policy) and optionally `u0`")
    p.add_argument("--dir", required=True, help="the folder of inputs, measurements and the state")
    p.add_argument("--u0", default=None, help="the first input (.npy or .csv, (N, m_u)); overrides the setup's u0")
    p.add_argument("--format", choices=FORMATS, default="npy", help="file format of inputs and measurements")
    p.add_argument("--wait", action="store_true", help="keep polling for the next measurement (Ctrl-C stops)")
    p.add_argument("--poll", type=float, default=1.0, help="seconds between polls with --wait (default 1)")
    p.add_argument("--until", type=int, default=None, help="stop once the measurement of this trial is awaited")


def _loop(args, parser) -> None:
    from pathlib import Path

    from jaxilc import hardware_loop

    try:
        policy, u0 = hardware_loop.load_setup(args.setup)
        if args.u0 is not None:
            u0 = hardware_loop.read_array(Path(args.u0), Path(args.u0).suffix.lstrip(".") or "npy")
        if args.poll <= 0:
            raise ValueError(f"--poll must be positive, got {args.poll}")
        hardware_loop.check_folder(Path(args.dir), policy, u0, args.format)
    except ValueError as err:
        parser.error(str(err))
    try:
        hardware_loop.loop(args.dir, policy, u0, fmt=args.format, wait=args.wait, poll=args.poll, until=args.until)
    except KeyboardInterrupt:
        print("stopped; the state is on disk: rerun to continue")


def _compile_cache(folder: str | None) -> None:
    """Keep XLA's compiled programs in ``folder`` (JAX's persistent compilation cache), so that
    a second run of a command skips its compiles; ``"off"`` keeps none. Default:
    ``$JAXILC_COMPILE_CACHE`` where set, else off (JAX's own ``$JAX_COMPILATION_CACHE_DIR``
    still applies). Off by default: one test worker aborted inside JAX's cache write while
    other processes wrote to the same folder."""
    import os

    import jax

    if folder is None:
        folder = os.environ.get("JAXILC_COMPILE_CACHE") or "off"
    if folder != "off":
        jax.config.update("jax_compilation_cache_dir", os.path.expanduser(folder))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="jaxilc", description="SQP-based iterative learning control in JAX")
    parser.add_argument("--compile-cache", metavar="DIR", default=None,
                        help="folder where XLA keeps the programs it compiles, so that a second run skips its "
                        "compiles (more than half of a --quick run's time), e.g. ~/.cache/jaxilc/xla; default "
                        "$JAXILC_COMPILE_CACHE, else off")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="a nonlinear 2-axis plant learning a figure-eight; prints rms per iteration")
    demo.add_argument("--iterations", type=int, default=10, help="ILC iterations (default 10)")
    demo.add_argument("--noise-std", type=float, default=1e-6, help="measurement noise std in metres (default 1e-6)")
    demo.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    import jaxilc.stage.train as train_module
    from jaxilc.stage import STAGES

    train = sub.add_parser("train", help="regenerate the case study's LM/NL1/NL2 weights from scratch (minutes)")
    train_module.add_arguments(train)
    sigma = sub.add_parser("sigma", help="print the prediction-error table of a stage's LM, NL1, NL2 against its machine")
    sigma.add_argument("--stage", choices=STAGES, default="precision", help="the stage (default precision)")
    _add_reproduce(sub)
    _add_tune(sub)
    _add_loop(sub)
    args = parser.parse_args(argv)
    _compile_cache(args.compile_cache)
    if args.command == "demo":
        from jaxilc import demo as demo_module

        try:
            demo_module.main(args.iterations, args.noise_std, args.seed)
        except ValueError as err:  # the arguments' checks, before any work
            parser.error(str(err))
    elif args.command == "train":
        train_module.run(args)
    elif args.command == "sigma":
        from jaxilc.stage import sigma_table

        train_module.print_sigma_table(sigma_table(stage=args.stage), args.stage)
    elif args.command == "reproduce":
        _reproduce(args, parser)
    elif args.command == "tune":
        _tune(args, parser)
    elif args.command == "loop":
        _loop(args, parser)


if __name__ == "__main__":
    main()
