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
from jaxilc.stage._models import WINDOWS, load_jacobian, load_model
from jaxilc.stage._stages import check_stage, plant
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
    stage: str = "precision"  #: the stage whose models and machine the study uses (:data:`~jaxilc.stage.STAGES`)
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
    check_stage(settings.stage)
    return settings


def _check_truth(truth: str) -> None:
    if truth not in TRUTHS:
        raise ValueError(f"truth must be one of {TRUTHS}, got {truth!r}")


def _lower(curves: dict, a: str, b: str) -> tuple[bool, str]:
    """Whether ``a``'s final median is lower than ``b``'s by :data:`LEVEL_MARGIN` or more with
    their 5-95 % bands apart, and the evidence."""
    fa, fb = curves[a]["median"][-1], curves[b]["median"][-1]
    (a_lo, a_hi), (b_lo, b_hi) = ((curves[n]["lo"][-1], curves[n]["hi"][-1]) for n in (a, b))
    lower_by = 1 - fa / fb
    apart = a_hi < b_lo or b_hi < a_lo
    return bool(lower_by >= LEVEL_MARGIN and a_hi < b_lo), (
        f"final median rms {a} {fa * 1e6:.2f} um vs {b} {fb * 1e6:.2f} um: {a} "
        f"{'lower' if lower_by >= 0 else 'higher'} by {abs(100 * lower_by):.1f} % (lower counts at "
        f"{100 * LEVEL_MARGIN:.0f} % or more with the 5-95 % bands apart); the bands "
        f"{'do not overlap' if apart else 'overlap'} ({a} {a_lo * 1e6:.2f}-{a_hi * 1e6:.2f}, {b} "
        f"{b_lo * 1e6:.2f}-{b_hi * 1e6:.2f} um)")


def _reach(curves: dict) -> tuple[float, dict]:
    """5 % above the best final median, and the iteration from which each median stays
    there (None: it does not end there; a median that dips below and rises again has not
    arrived)."""
    near = 1.05 * min(c["median"][-1] for c in curves.values())

    def settled(median):
        above = np.flatnonzero(np.asarray(median) > near)
        return 0 if above.size == 0 else None if above[-1] == len(median) - 1 else int(above[-1]) + 1

    return near, {name: settled(c["median"]) for name, c in curves.items()}


def _faster(curves: dict, a: str, b: str) -> tuple[bool, str]:
    """Whether ``a``'s median gets within 5 % of the better final value, to stay,
    :data:`SPEED_MARGIN` or more iterations before ``b``'s (or ``b``'s never does), and the
    evidence."""
    near, reach = _reach({a: curves[a], b: curves[b]})
    ok = reach[a] is not None and (reach[b] is None or reach[a] + SPEED_MARGIN <= reach[b])
    return bool(ok), (f"iteration from which the median rms stays within 5 % of the better final value "
                      f"({near * 1e6:.2f} um): {a} {reach[a]}, {b} {reach[b]} (None: never; faster counts "
                      f"{SPEED_MARGIN} or more iterations earlier)")


def findings(curves_xi: dict, finals_by_init: dict, spread_by_init: dict, grid: dict) -> list:
    """The paper's findings, each judged on our figures. ``curves_xi``: LM/NL1 bands from the
    constant-velocity start; ``finals_by_init`` / ``spread_by_init``: LM's final median and
    5-95 % band per initialisation; ``grid``: ``c`` and the median rms after ``k_first`` and
    ``k_last`` iterations for each ``c``."""
    lm, nl1 = curves_xi["LM"]["median"], curves_xi["NL1"]["median"]
    ratio = max(lm[-1], nl1[-1]) / min(lm[-1], nl1[-1])
    lower, lower_evidence = _lower(curves_xi, "LM", "NL1")
    faster, faster_evidence = _faster(curves_xi, "LM", "NL1")
    findings = [
        {"finding": "LM and NL1 derivatives converge to the same order of magnitude",
         "reproduced": bool(ratio < 10),
         "evidence": f"final median rms LM {lm[-1] * 1e6:.2f} um, NL1 {nl1[-1] * 1e6:.2f} um (ratio {ratio:.2f})"},
        {"finding": "LM converges to a lower error than NL1", "reproduced": lower, "evidence": lower_evidence},
        {"finding": "LM converges faster than NL1", "reproduced": faster, "evidence": faster_evidence},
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


HYPOTHESIS = ("a system with more pronounced nonlinearities would experience faster convergence with ILC steps "
              "relying on the nonlinear model")  #: the paper's words (its conclusion)


def hypothesis(curves: dict) -> dict:
    """The paper's hypothesis (:data:`HYPOTHESIS`) judged on one pair of studies, with the
    rules and margins of the LM-over-NL1 findings turned round: it holds when NL1's
    derivatives converge faster than LM's (its median within 5 % of the better final value,
    to stay, :data:`SPEED_MARGIN` or more iterations earlier) or to a lower error (by
    :data:`LEVEL_MARGIN`, the 5-95 % bands apart). ``curves``: the LM and NL1 bands from one
    start. Returns ``{"holds", "faster", "lower", "reach", "evidence"}`` (``reach``: the
    iteration from which each median stays within 5 % of the better final value, None for
    never)."""
    faster, faster_evidence = _faster(curves, "NL1", "LM")
    lower, lower_evidence = _lower(curves, "NL1", "LM")
    return {"holds": faster or lower, "faster": faster, "lower": lower,
            "reach": _reach({n: curves[n] for n in ("LM", "NL1")})[1],
            "evidence": f"NL1 faster: {faster} ({faster_evidence}); NL1 lower: {lower} ({lower_evidence})"}


def machine(truth: str, stage: str = "precision"):
    """The plant that plays the machine: ``"nl2"`` (``stage``'s trained NL2) or ``"stage"``
    (``stage``'s own machine: for ``"precision"``, the physics simulator)."""
    _check_truth(truth)
    return load_model("nl2", stage=stage) if truth == "nl2" else plant(stage)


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


def study(settings: Settings, derivatives: str, start: str = "constant_velocity", c=None):
    """One study of the paper's protocol under ``settings`` (checked here): NL2 (or the
    stage's machine, ``settings.truth``) plays the machine, ``derivatives`` (``"LM"``, with
    its Jacobian kept, or ``"NL1"``) supplies them, from the initial input ``start`` (one of
    :data:`~jaxilc.stage.INITIAL_INPUTS`, applied as it is) over the exponents ``c``
    (default ``(settings.c,)``). Returns the :class:`jaxilc.StudyResult`, one row per ``c``."""
    import jaxilc

    settings = check_settings(settings)
    if derivatives not in ("LM", "NL1"):
        raise ValueError(f"derivatives must be 'LM' or 'NL1', got {derivatives!r}")
    letter = {"scale": settings.scale, "rounding": settings.rounding}
    name = derivatives.lower()
    c = (settings.c,) if c is None else tuple(c)
    policy = jaxilc.SQPILC(_target.problem(**letter), load_model(name, stage=settings.stage),
                           step_size=jaxilc.power_decay(settings.eta0, settings.c),
                           jacobian=load_jacobian(name, stage=settings.stage), constant_jacobian=name == "lm",
                           solver=jaxilc.QPSolver("auto", max_active=settings.max_active),
                           feasible_start=False,  # the paper's protocol: each start applied as it is
                           window=WINDOWS.get(name))
    return jaxilc.study(policy, machine(settings.truth, settings.stage),
                        initial_input(start, **letter, stage=settings.stage), iterations=settings.iterations,
                        realizations=settings.realizations, noise_std=settings.noise_std, seed=settings.seed,
                        over=(lambda p: p.step_size.c, np.asarray(c)), width=settings.width)


def run_studies(settings: Settings, progress: bool = True) -> Studies:
    """Every study of the paper's figures, for ``settings`` (checked here)."""
    import tqdm

    settings = check_settings(settings)
    say = tqdm.tqdm.write if progress else (lambda *_: None)
    letter = {"scale": settings.scale, "rounding": settings.rounding}
    say(f"{settings.stage} stage; initial inputs: constant velocity, time-optimal (LM), refined (NL1) ...")
    inits = {kind: initial_input(kind, **letter, stage=settings.stage) for kind in INITIAL_INPUTS}

    # every LM study sweeps the whole grid of exponents, so that all three share one
    # compilation (LM's QPs cost little); the comparison studies keep the row of c, and the
    # time-optimal one's whole grid is the c-grid figure's
    grid_c = tuple(sorted({settings.c, *settings.c_grid, *COMPARE_C}))
    jobs = [("init_xi", name, "constant_velocity") for name in ("LM", "NL1")]
    jobs += [("inits", name, kind) for name in ("LM", "NL1") for kind in ("time_optimal", "refined")]
    runs, timings = {}, {}
    for group, name, kind in tqdm.tqdm(jobs, desc="studies", unit="study", disable=not progress):
        t0 = time.perf_counter()
        cs = grid_c if name == "LM" else (settings.c,)
        res = study(settings, name, kind, cs)
        runs[group, name, kind] = _row(res, cs.index(settings.c))
        if (name, kind) == ("LM", "time_optimal"):
            runs["c_grid", name, kind] = res
        timings[f"{group}/{name}/{kind}"] = round(time.perf_counter() - t0, 2)
        say(f"  {group:8s} {name:4s} {kind:18s} c={settings.c}: final median rms "
            f"{runs[group, name, kind].summary.median[0, -1] * 1e6:.2f} um ({timings[f'{group}/{name}/{kind}']:.0f} s)")
    timings["c_grid/LM/time_optimal"] = 0.0

    return Studies(_target.problem(**letter), machine(settings.truth, settings.stage), inits, runs, timings)
