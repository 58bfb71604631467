"""The paper's study (§5) on the letter 'r': its settings, the study jobs and the rules
that judge each finding. Plain data in, plain data out; files, figures and the command line
are :mod:`jaxilc.reproduce`'s.

NL2 (or the physics simulator, ``truth="stage"``) plays the machine; LM or NL1 supplies the
derivatives. Every study is one :func:`jaxilc.study` call (noise realizations × step-size
exponents in one ``jax.vmap``).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from jaxilc._checks import as_array, check_int, check_nonnegative
from jaxilc.stage import _target
from jaxilc.stage._inputs import INITIAL_INPUTS, initial_input
from jaxilc.stage._models import load_jacobian, load_model
from jaxilc.stage._simulator import simulator
from jaxilc.stage._target import TARGET_ROUNDING, TARGET_SCALE

TRUTHS = ("nl2", "stage")
COMPARE_C = (0.2, 0.5, 0.9)  #: the exponents of the normalised-error figure
AFTER = 20  #: iterations of the before/after figures
LEVEL_MARGIN = 0.05  #: a lower final error counts when it is lower by this fraction, bands apart
SPEED_MARGIN = 2  #: faster counts when it gets within 5 % of the final value this many iterations earlier


class Settings(NamedTuple):
    """What a reproduction run does; :data:`FULL` and :data:`QUICK` are the presets."""

    realizations: int = 20
    iterations: int = 50
    c: float = 0.5  #: step-size exponent of the comparison studies
    c_grid: tuple = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.9, 1.0)
    eta0: float = 0.3  #: first step size, inferred (docs/reproduction.md, the regime sweep)
    noise_std: float = 5e-6  #: measurement noise per sample and axis, m (the regime sweep)
    truth: str = "nl2"
    seed: int = 0
    scale: float = TARGET_SCALE  #: the letter's size, relative to 9 x 15 mm (:func:`jaxilc.stage.letter_r`)
    rounding: float = TARGET_ROUNDING  #: the letter's corner rounding, samples
    max_active: int | None = None  #: slots of the hot-started active-set solve (None: its default, max(128, n/4), a QP with more active rows going to the interior-point path; a number: a QP with more is rejected)
    width: int | None = None  #: members of each study run at once (:func:`jaxilc.study`'s ``width``; None: all); 1 pays where the QPs have hundreds of active rows


FULL = Settings()
QUICK = Settings(realizations=2, iterations=20, c_grid=COMPARE_C)


def check_settings(settings: Settings) -> Settings:
    """Refuse settings a run could not honour, before any work starts."""
    from jaxilc._schedules import power_decay

    for name in ("realizations", "iterations"):
        check_int(getattr(settings, name), name)
    for c in (settings.c, *settings.c_grid):
        power_decay(settings.eta0, c)  # the schedule's own rules: eta0 > 0, c >= 0
    check_nonnegative(as_array(settings.noise_std, "noise_std", ndim=0), "noise_std")
    if not settings.scale > 0:
        raise ValueError(f"scale must be positive, got {settings.scale}")
    check_nonnegative(as_array(settings.rounding, "rounding", ndim=0), "rounding")
    for name in ("max_active", "width"):
        if getattr(settings, name) is not None:
            check_int(getattr(settings, name), name)
    _check_truth(settings.truth)
    return settings


def _check_truth(truth: str) -> None:
    if truth not in TRUTHS:
        raise ValueError(f"truth must be one of {TRUTHS}, got {truth!r}")


def findings(curves_xi: dict, finals_by_init: dict, spread_by_init: dict, grid: dict) -> list:
    """The paper's findings, each judged on our figures. ``curves_xi``: LM/NL1 bands from the
    constant-velocity start; ``finals_by_init`` / ``spread_by_init``: LM's final median and
    5-95 % band per initialisation; ``grid``: ``c`` and the median rms after ``k_first`` and
    ``k_last`` iterations for each ``c``."""
    lm, nl1 = curves_xi["LM"]["median"], curves_xi["NL1"]["median"]
    ratio = max(lm[-1], nl1[-1]) / min(lm[-1], nl1[-1])
    lower_by = 1 - lm[-1] / nl1[-1]
    (lm_lo, lm_hi), (nl1_lo, nl1_hi) = ((curves_xi[n]["lo"][-1], curves_xi[n]["hi"][-1]) for n in ("LM", "NL1"))
    apart = lm_hi < nl1_lo or nl1_hi < lm_lo
    near = 1.05 * min(lm[-1], nl1[-1])
    reach = {name: int(np.argmax(c <= near)) if np.any(c <= near) else None for name, c in (("LM", lm), ("NL1", nl1))}
    faster = reach["LM"] is not None and (reach["NL1"] is None or reach["LM"] + SPEED_MARGIN <= reach["NL1"])
    findings = [
        {"finding": "LM and NL1 derivatives converge to the same order of magnitude",
         "reproduced": bool(ratio < 10),
         "evidence": f"final median rms LM {lm[-1] * 1e6:.2f} um, NL1 {nl1[-1] * 1e6:.2f} um (ratio {ratio:.2f})"},
        {"finding": "LM converges to a lower error than NL1",
         "reproduced": bool(lower_by >= LEVEL_MARGIN and lm_hi < nl1_lo),
         "evidence": f"final median rms LM {lm[-1] * 1e6:.2f} um vs NL1 {nl1[-1] * 1e6:.2f} um: LM "
         f"{'lower' if lower_by >= 0 else 'higher'} by {abs(100 * lower_by):.1f} % (reproduced when lower by "
         f"{100 * LEVEL_MARGIN:.0f} % or more with the 5-95 % bands apart); the bands "
         f"{'do not overlap' if apart else 'overlap'} (LM {lm_lo * 1e6:.2f}-{lm_hi * 1e6:.2f}, NL1 "
         f"{nl1_lo * 1e6:.2f}-{nl1_hi * 1e6:.2f} um)"},
        {"finding": "LM converges faster than NL1",
         "reproduced": bool(faster),
         "evidence": f"iterations until the median rms is within 5 % of the better final value ({near * 1e6:.2f} um): "
         f"LM {reach['LM']}, NL1 {reach['NL1']} (None: never; reproduced when LM gets there {SPEED_MARGIN} or more "
         "iterations earlier)"},
    ]
    finals = dict(finals_by_init)
    lo_name, hi_name = min(finals, key=finals.get), max(finals, key=finals.get)
    separated = spread_by_init[lo_name][1] < spread_by_init[hi_name][0]
    findings.append(
        {"finding": "the initialisation changes the final error (local minima)",
         "reproduced": bool(separated and finals[hi_name] > 1.1 * finals[lo_name]),
         "evidence": "final median rms with LM: "
         + ", ".join(f"{k} {v * 1e6:.2f} um" for k, v in finals.items())
         + f"; highest/lowest {finals[hi_name] / finals[lo_name]:.3f} (reproduced above 1.1 with the 5-95 % bands"
         f" apart); the bands of {lo_name} and {hi_name} {'do not overlap' if separated else 'overlap'}"})
    ok, evidence = c_verdict(grid["c"], grid["first"], grid["last"], grid["k_first"], grid["k_last"])
    findings.append({"finding": "c between about 0.3 and 0.6 decreases fast without hurting the steady state",
                     "reproduced": ok, "evidence": evidence})
    return findings


def c_verdict(c, first, last, k_first: int, k_last: int) -> tuple[bool, str]:
    """The rule for the paper's finding on ``c``: reproduced when some ``c`` in [0.3, 0.6]
    has a median rms within 2 % of the best ``c``'s both after ``k_first`` iterations
    (``first``) and after ``k_last`` (``last``), while some smaller and some larger ``c``
    do not. Returns ``(reproduced, evidence)``."""
    c, first, last = np.asarray(c), np.asarray(first), np.asarray(last)
    mid = (c >= 0.3 - 1e-9) & (c <= 0.6 + 1e-9)
    table = ", ".join(f"c={ci:.1f}: {a * 1e6:.2f}/{b * 1e6:.2f} um" for ci, a, b in zip(c, first, last))
    if not (mid.any() and (c < 0.3 - 1e-9).any() and (c > 0.6 + 1e-9).any()):
        return False, f"the grid {c.tolist()} needs exponents below 0.3, in [0.3, 0.6] and above 0.6"
    good = (first <= 1.02 * first.min()) & (last <= 1.02 * last.min())  # within 2 % of the best at both
    low_loses, high_loses = not good[c < 0.3 - 1e-9].all(), not good[c > 0.6 + 1e-9].all()
    ok = bool(good[mid].any() and low_loses and high_loses)
    return ok, (f"median rms after {k_first} / {k_last} iterations: {table}; reproduced when "
                "some c in [0.3, 0.6] is within 2 % of the best c at both while some smaller and some larger "
                f"c are not (mid c good: {bool(good[mid].any())}, smaller c worse: {low_loses}, "
                f"larger c worse: {high_loses})")


def machine(truth: str):
    """The plant that plays the machine: ``"nl2"`` (the trained NL2) or ``"stage"`` (the
    physics simulator)."""
    _check_truth(truth)
    return load_model("nl2") if truth == "nl2" else simulator()


def _row(res, i: int):
    """The study ``res`` restricted to its ``i``-th swept value."""
    import jax

    import jaxilc

    result = jax.tree.map(lambda a: a[i:i + 1], res.result)
    return jaxilc.StudyResult(res.values[i:i + 1], result, jaxilc.summarize(result.rms))


class Studies(NamedTuple):
    """What :func:`run_studies` returns: the problem, the machine, the initial inputs, the
    :class:`jaxilc.StudyResult` per job ``(group, model, initial input)`` and each job's
    seconds. ``("c_grid", "LM", "time_optimal")`` is the whole grid of the time-optimal LM
    study, whose row of ``c`` is ``("inits", "LM", "time_optimal")``: one run, its seconds
    counted there (0 for the grid)."""

    problem: object
    truth: object
    inits: dict
    runs: dict
    timings: dict


def run_studies(settings: Settings, progress: bool = True) -> Studies:
    """Every study of the paper's figures, for ``settings`` (checked here)."""
    import tqdm

    import jaxilc

    settings = check_settings(settings)
    say = tqdm.tqdm.write if progress else (lambda *_: None)
    letter = {"scale": settings.scale, "rounding": settings.rounding}
    problem = _target.problem(**letter)
    truth = machine(settings.truth)
    models = {"LM": load_model("lm"), "NL1": load_model("nl1")}
    jacobians = {"LM": load_jacobian("lm"), "NL1": load_jacobian("nl1")}
    say("initial inputs: constant velocity, time-optimal (LM), refined (NL1) ...")
    inits = {kind: initial_input(kind, **letter) for kind in INITIAL_INPUTS}
    K, R = settings.iterations, settings.realizations
    solver = jaxilc.QPSolver("auto", max_active=settings.max_active)

    # every LM study sweeps the whole grid of exponents, so that all three share one
    # compilation (LM's QPs cost little); the comparison studies keep the row of c, and the
    # time-optimal one's whole grid is the c-grid figure's
    grid_c = tuple(sorted({settings.c, *settings.c_grid, *COMPARE_C}))
    jobs = [("init_xi", name, "constant_velocity") for name in models]
    jobs += [("inits", name, kind) for name in models for kind in ("time_optimal", "refined")]
    runs, timings = {}, {}
    for group, name, kind in tqdm.tqdm(jobs, desc="studies", unit="study", disable=not progress):
        t0 = time.perf_counter()
        cs = grid_c if name == "LM" else (settings.c,)
        policy = jaxilc.SQPILC(problem, models[name], step_size=jaxilc.power_decay(settings.eta0, settings.c),
                               jacobian=jacobians[name], constant_jacobian=name == "LM", solver=solver,
                               feasible_start=False)  # the paper's protocol: each start applied as it is
        res = jaxilc.study(policy, truth, inits[kind], iterations=K, realizations=R, noise_std=settings.noise_std,
                           seed=settings.seed, over=(lambda p: p.step_size.c, np.asarray(cs)),
                           width=settings.width)
        runs[group, name, kind] = _row(res, cs.index(settings.c))
        if (name, kind) == ("LM", "time_optimal"):
            runs["c_grid", name, kind] = res
        timings[f"{group}/{name}/{kind}"] = round(time.perf_counter() - t0, 2)
        say(f"  {group:8s} {name:4s} {kind:18s} c={settings.c}: final median rms "
            f"{runs[group, name, kind].summary.median[0, -1] * 1e6:.2f} um ({timings[f'{group}/{name}/{kind}']:.0f} s)")
    timings["c_grid/LM/time_optimal"] = 0.0

    return Studies(problem, truth, inits, runs, timings)
