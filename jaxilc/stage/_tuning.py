r"""Tuning SQP-ILC on the letter 'r' by gradient (:func:`jaxilc.tune`), against the paper's
power decay with ``c = 0.5`` and against the best ``c`` of a grid search that costs as many
experiments. Plain data in, plain data out; :mod:`jaxilc.tune_letter` writes the files.

NL2 plays the machine, LM supplies the derivatives, the start is the time-optimal input.
Tuning costs ``steps × realizations × (iterations + 1)`` experiments; the grid then has
``steps`` exponents ``c`` (with the study's ``η0``, :data:`jaxilc.stage.FULL`) on the same training realizations,
and its best ``c`` is the one with the lowest mean measure (final rms, or its mean over the
iterations) there. All three are judged
on ``held_out`` noise realizations that no choice saw.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from jaxilc._checks import as_array, check_int, check_nonnegative, check_positive
from jaxilc._study import NOISE_STD
from jaxilc._tune import MEASURES
from jaxilc.stage._inputs import initial_input
from jaxilc.stage._models import load_jacobian, load_model
from jaxilc.stage._paper import FULL, machine
from jaxilc.stage._target import problem as letter_problem

TUNED = ("schedule", "per_iteration", "weights")
PAPER_C = 0.5


class TuneSettings(NamedTuple):
    """What ``jaxilc tune`` does."""

    tuned: str = "schedule"  #: η0 and c, a free η_1..η_K, or the weights Qa and Ra
    measure: str = "final"  #: rms after the last iteration, or "area": mean rms over 1..K
    iterations: int = 10
    steps: int = 30
    learning_rate: float = 0.05
    realizations: int = 8
    held_out: int = 16
    noise_std: float = NOISE_STD
    seed: int = 0
    held_out_seed: int = 1000
    c_max: float = 1.5  #: the grid's exponents are spread over [0, c_max]


def check_tune_settings(settings: TuneSettings) -> TuneSettings:
    """Refuse settings a run could not honour, before any work starts."""
    if settings.tuned not in TUNED:
        raise ValueError(f"tuned must be one of {TUNED}, got {settings.tuned!r}")
    if settings.measure not in MEASURES:
        raise ValueError(f"measure must be one of {MEASURES}, got {settings.measure!r}")
    for name in ("iterations", "steps", "realizations", "held_out"):
        check_int(getattr(settings, name), name)
    for name in ("seed", "held_out_seed"):
        check_int(getattr(settings, name), name, minimum=0)
    if settings.seed == settings.held_out_seed:
        raise ValueError("held_out_seed must differ from seed")
    check_positive(as_array(settings.learning_rate, "learning_rate", ndim=0), "learning_rate")
    check_positive(as_array(settings.c_max, "c_max", ndim=0), "c_max")
    check_nonnegative(as_array(settings.noise_std, "noise_std", ndim=0), "noise_std")
    return settings


DEFAULT = TuneSettings()


def _measure(rms: np.ndarray, measure: str) -> np.ndarray:
    """The tuning measure of each run from rms curves ``(..., K+1)``, as :func:`jaxilc.tune` takes it."""
    return rms[..., -1] if measure == "final" else rms[..., 1:].mean(axis=-1)


def tune_letter(settings: TuneSettings = DEFAULT, progress: bool = True) -> dict:
    """Tune, grid-search and compare on held-out noise; every number the report needs."""
    import equinox as eqx
    import optax

    import jaxilc

    settings = check_tune_settings(settings)
    K, R = settings.iterations, settings.realizations
    problem, truth = letter_problem(), machine("nl2")
    u0 = initial_input("time_optimal")
    paper = jaxilc.SQPILC(problem, load_model("lm"), step_size=jaxilc.power_decay(FULL.eta0, PAPER_C),
                          jacobian=load_jacobian("lm"), constant_jacobian=True)
    if settings.tuned == "schedule":
        start = paper
        tuned, bounds = (lambda p: (p.step_size.eta0, p.step_size.c)), ("unit", "positive")
    elif settings.tuned == "per_iteration":
        etas = np.arange(1, K + 1) ** -PAPER_C  # the paper's schedule, free from here
        start = eqx.tree_at(lambda p: p.step_size, paper, jaxilc.per_iteration(etas))
        tuned, bounds = (lambda p: p.step_size.etas), "unit"
    else:
        start = paper
        tuned, bounds = (lambda p: (p.problem.Qa, p.problem.Ra)), "positive"
    common = {"iterations": K, "noise_std": settings.noise_std}

    t0 = time.perf_counter()
    res = jaxilc.tune(start, truth, u0, tuned=tuned, bounds=bounds, measure=settings.measure, steps=settings.steps,
                      optimizer=optax.adam(settings.learning_rate), realizations=R, held_out=settings.held_out,
                      seed=settings.seed, held_out_seed=settings.held_out_seed, progress=progress, **common)
    tune_seconds = time.perf_counter() - t0

    # the same experiments spent on a grid of c (the study's η0), judged on the training noise
    cs = np.linspace(0.0, settings.c_max, settings.steps)
    t0 = time.perf_counter()
    grid = jaxilc.study(paper, truth, u0, realizations=R, seed=settings.seed,
                        over=(lambda p: p.step_size.c, cs), **common)
    grid_seconds = time.perf_counter() - t0
    grid_train = _measure(grid.result.rms, settings.measure).mean(axis=1)
    best_c = float(cs[int(np.argmin(grid_train))])

    # forward-only cost of one batched study of R realizations (compiled: the grid's program
    # is for P = steps members, so time a study of one member twice and keep the second)
    for _ in range(2):
        t0 = time.perf_counter()
        jaxilc.study(paper, truth, u0, realizations=R, seed=settings.seed, **common)
        forward_seconds = time.perf_counter() - t0

    contenders = {
        f"paper c (eta0 = {FULL.eta0:g}, c = {PAPER_C})": paper,
        f"grid best (eta0 = {FULL.eta0:g}, c = {best_c:.3f})": eqx.tree_at(lambda p: p.step_size.c, paper,
                                                                 jaxilc.power_decay(1.0, best_c).c),
        f"tuned ({settings.tuned})": res.policy,
    }
    judged = {}
    for label, policy in contenders.items():
        s = jaxilc.study(policy, truth, u0, realizations=settings.held_out, seed=settings.held_out_seed, **common)
        m = _measure(s.result.rms, settings.measure)[0]
        judged[label] = {"median": s.summary.median[0], "lo": s.summary.q05[0], "hi": s.summary.q95[0],
                         "mean": float(m.mean()), "std": float(m.std()),
                         "sem": float(m.std(ddof=1) / np.sqrt(m.size)) if m.size > 1 else float("nan")}
    params = res.params if isinstance(res.params, tuple) else (res.params,)
    return {
        "settings": settings._asdict(),
        "tuned_params": [np.asarray(p) for p in params],
        "train": res.train, "held_out": res.held_out, "skipped": res.skipped,
        "step_seconds": res.seconds, "tune_seconds": tune_seconds, "forward_seconds": forward_seconds,
        "grid": {"c": cs, "train_mean": grid_train, "best_c": best_c, "seconds": grid_seconds},
        "held_out_comparison": judged,
        "experiments": {"tuning": settings.steps * R * (K + 1), "grid": cs.size * R * (K + 1)},
    }
