"""``jaxilc tune``: SQP-ILC on the letter 'r' tuned by gradient through the loop, against
the paper's schedule and a grid search of the same cost (:func:`jaxilc.stage.tune_letter`).
Writes ``tune_history.png``, ``tune_compare.png`` and ``tune.json`` (last: its presence
means the run completed), each atomically.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jaxilc._files import atomic_write

FILES = ("tune_history.png", "tune_compare.png", "tune.json")


def check_out(out: Path, force: bool) -> None:
    """``out`` must not already hold a tuning report unless ``force``."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    held = [name for name in FILES if (out / name).exists()]
    if held and not force:
        raise FileExistsError(f"{out} already holds {', '.join(held)}; pass --force to overwrite")


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def report(out, settings, *, force: bool = False, progress: bool = True) -> dict:
    """Run :func:`jaxilc.stage.tune_letter` and write its figures and ``tune.json``."""
    from jaxilc import plots
    from jaxilc.stage import check_tune_settings, tune_letter

    settings = check_tune_settings(settings)
    out = Path(out)
    check_out(out, force)
    out.mkdir(parents=True, exist_ok=True)
    results = tune_letter(settings, progress)
    judged = results["held_out_comparison"]
    K = settings.iterations
    plots.tuning_history(
        out / FILES[0], results["train"], results["held_out"],
        references={f"held-out, {label}": v["mean"] for label, v in judged.items() if "tuned" not in label},
        ylabel=_what(settings.measure, K) + " (µm)",
        title=f"tuning {settings.tuned} (NL2 machine, LM derivatives, {settings.realizations} training realizations)")
    plots.error_vs_iteration(out / FILES[1], {label: {k: v[k] for k in ("median", "lo", "hi")} for label, v in judged.items()},
                             title=f"{settings.held_out} held-out realizations, noise {settings.noise_std * 1e6:g} µm")
    with atomic_write(out / FILES[2], "w") as f:
        json.dump(_plain(results), f, indent=1)
    return results


def _what(measure: str, iterations: int) -> str:
    return f"mean rms after {iterations} iterations" if measure == "final" else \
        f"mean over iterations 1-{iterations} of the rms"


def print_summary(results: dict) -> None:
    """The table a user reads at the end of a run."""
    s = results["settings"]
    print(f"\n{_what(s['measure'], s['iterations'])} on {s['held_out']} held-out realizations (± standard error):")
    for label, v in results["held_out_comparison"].items():
        print(f"  {label:40s} {v['mean'] * 1e6:9.3f} ± {v['sem'] * 1e6:.3f} um")
    print(f"tuned values: {[np.round(p[-1], 6).tolist() for p in results['tuned_params']]}")
    print(f"experiments: tuning {results['experiments']['tuning']}, grid {results['experiments']['grid']}; "
          f"tuning {results['tune_seconds']:.0f} s (median step {np.median(results['step_seconds']):.2f} s), "
          f"grid {results['grid']['seconds']:.0f} s, one forward study {results['forward_seconds']:.2f} s")
    skipped = int(np.sum(results["skipped"]))
    if skipped:
        print(f"{skipped} realization-steps left out of the gradient (non-finite or failed QP)")
