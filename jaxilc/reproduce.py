"""``jaxilc reproduce``: the paper's study (§5) on the precision-stage case study.

NL2 (or the physics simulator, ``truth="stage"``) plays the machine; LM or NL1 supplies the
derivatives. Every study is one :func:`jaxilc.study` call (noise realizations × step-size
exponents in one ``jax.vmap``). Writes one PNG per paper figure and ``results.json`` (the
numbers behind every figure, the σ table, the settings and which findings reproduce), each
atomically; ``results.json`` is written last, so its presence means the run completed.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxilc._checks import check_int
from jaxilc._files import atomic_write
from jaxilc._study import NOISE_STD

TRUTHS = ("nl2", "stage")
FIGURES = (
    "error_vs_iteration_init_xi.png",
    "error_vs_iteration_inits.png",
    "deviation_vs_time_lm.png",
    "deviation_vs_time_nl1.png",
    "xy_detail.png",
    "normalised_vs_iteration.png",
    "rms_vs_c.png",
)
COMPARE_C = (0.2, 0.5, 0.9)  #: the exponents of the normalised-error figure
AFTER = 20  #: iterations of the before/after figures


class Settings(NamedTuple):
    """What a reproduction run does; :data:`FULL` and :data:`QUICK` are the presets."""

    realizations: int = 6
    iterations: int = 50
    c: float = 0.5  #: step-size exponent of the comparison studies
    c_grid: tuple = (0.1, 0.2, 0.3, 0.5, 0.7, 0.9, 1.0)
    eta0: float = 1.0
    noise_std: float = NOISE_STD
    truth: str = "nl2"
    seed: int = 0


FULL = Settings()
QUICK = Settings(realizations=2, iterations=20, c_grid=COMPARE_C)


def check_settings(settings: Settings) -> Settings:
    """Refuse settings a run could not honour, before any work starts."""
    for name in ("realizations", "iterations"):
        check_int(getattr(settings, name), name)
    cs = (settings.c, *settings.c_grid, *COMPARE_C)
    if not all(0 < float(c) <= 1 for c in cs):
        raise ValueError(f"step-size exponents c must lie in (0, 1], got {settings.c_grid} and c={settings.c}")
    if settings.truth not in TRUTHS:
        raise ValueError(f"truth must be one of {TRUTHS}, got {settings.truth!r}")
    if not settings.noise_std >= 0:
        raise ValueError(f"noise_std must be non-negative, got {settings.noise_std}")
    if not settings.eta0 > 0:
        raise ValueError(f"eta0 must be positive, got {settings.eta0}")
    return settings


def check_out(out: Path, force: bool) -> None:
    """``out`` must not already hold results unless ``force``."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    held = [name for name in ("results.json", *FIGURES) if (out / name).exists()]
    if held and not force:
        raise FileExistsError(f"{out} already holds results ({', '.join(held[:3])}...); pass --force to overwrite")


def write_json(path: Path, data) -> None:
    """Write ``data`` as JSON atomically (temporary file in the same folder, then rename)."""
    with atomic_write(path, "w") as f:
        json.dump(data, f, indent=1)


def _um(x) -> list:
    return np.round(np.asarray(x) * 1e6, 4).tolist()


def _band(summary, index=0) -> dict:
    """Median and 5–95 % band of one row of a summary, for plots and JSON (m)."""
    return {"median": summary.median[index], "lo": summary.q05[index], "hi": summary.q95[index]}


def _band_um(band: dict) -> dict:
    return {key: _um(value) for key, value in band.items()}


def _findings(curves_xi: dict, finals_by_init: dict, spread_by_init: dict, grid: dict) -> list:
    """The paper's findings, each judged on our figures. ``curves_xi``: LM/NL1 bands from the
    constant-velocity start; ``finals_by_init`` / ``spread_by_init``: LM's final median and
    5-95 % band per initialisation; ``grid``: ``c`` and the median rms after ``k_first`` and
    ``k_last`` iterations for each ``c``."""
    lm, nl1 = curves_xi["LM"]["median"], curves_xi["NL1"]["median"]
    ratio = max(lm[-1], nl1[-1]) / min(lm[-1], nl1[-1])
    near = 1.05 * min(lm[-1], nl1[-1])
    reach = {name: int(np.argmax(c <= near)) if np.any(c <= near) else None for name, c in (("LM", lm), ("NL1", nl1))}
    faster = reach["LM"] is not None and (reach["NL1"] is None or reach["LM"] < reach["NL1"])
    findings = [
        {"finding": "LM and NL1 derivatives converge to the same order of magnitude",
         "reproduced": bool(ratio < 10),
         "evidence": f"final median rms LM {lm[-1] * 1e6:.2f} um, NL1 {nl1[-1] * 1e6:.2f} um (ratio {ratio:.2f})"},
        {"finding": "LM converges to a lower error than NL1",
         "reproduced": bool(lm[-1] < nl1[-1]),
         "evidence": f"final median rms LM {lm[-1] * 1e6:.2f} um vs NL1 {nl1[-1] * 1e6:.2f} um"},
        {"finding": "LM converges faster than NL1",
         "reproduced": bool(faster),
         "evidence": f"iterations until the median rms is within 5 % of the better final value ({near * 1e6:.2f} um): "
         f"LM {reach['LM']}, NL1 {reach['NL1']} (None: never)"},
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
    c = np.asarray(grid["c"])
    first, last = np.asarray(grid["first"]), np.asarray(grid["last"])
    mid = (c >= 0.3 - 1e-9) & (c <= 0.6 + 1e-9)
    table = ", ".join(f"c={ci:.1f}: {a * 1e6:.2f}/{b * 1e6:.2f} um" for ci, a, b in zip(c, first, last))
    if mid.any() and (c < 0.3 - 1e-9).any() and (c > 0.6 + 1e-9).any():
        good = (first <= 1.02 * first.min()) & (last <= 1.02 * last.min())  # within 2 % of the best at both
        low_loses, high_loses = not good[c < 0.3 - 1e-9].all(), not good[c > 0.6 + 1e-9].all()
        ok = bool(good[mid].any() and low_loses and high_loses)
        evidence = (f"median rms after {grid['k_first']} / {grid['k_last']} iterations: {table}; reproduced when "
                    "some c in [0.3, 0.6] is within 2 % of the best c at both while some smaller and some larger "
                    f"c are not (mid c good: {bool(good[mid].any())}, smaller c worse: {low_loses}, "
                    f"larger c worse: {high_loses})")
    else:
        ok, evidence = False, f"the grid {c.tolist()} needs exponents below 0.3, in [0.3, 0.6] and above 0.6"
    findings.append({"finding": "c between about 0.3 and 0.6 decreases fast without hurting the steady state",
                     "reproduced": ok, "evidence": evidence})
    return findings


def machine(truth: str):
    """The plant that plays the machine: ``"nl2"`` (the trained NL2) or ``"stage"`` (the
    physics simulator)."""
    import jaxilc.stage as stage

    if truth not in TRUTHS:
        raise ValueError(f"truth must be one of {TRUTHS}, got {truth!r}")
    return stage.load_model("nl2") if truth == "nl2" else stage.simulator()


def _row(res, i: int):
    """The study ``res`` restricted to its ``i``-th swept value."""
    import jax

    import jaxilc

    result = jax.tree.map(lambda a: a[i:i + 1], res.result)
    return jaxilc.StudyResult(res.values[i:i + 1], result, jaxilc.summarize(result.rms))


def reproduce(out, settings: Settings = FULL, *, force: bool = False, progress: bool = True) -> dict:
    """Run the study with ``settings``, write the figures and ``results.json`` to ``out``;
    returns the results."""
    import jax
    import tqdm

    import jaxilc
    import jaxilc.stage as stage
    from jaxilc import plots

    settings = check_settings(settings)
    out = Path(out)
    check_out(out, force)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    say = tqdm.tqdm.write if progress else (lambda *_: None)

    problem = stage.problem()
    xi = np.asarray(problem.target)
    truth = machine(settings.truth)
    models = {"LM": stage.load_model("lm"), "NL1": stage.load_model("nl1")}
    jacobians = {"LM": stage.load_jacobian("lm"), "NL1": stage.load_jacobian("nl1")}
    say("initial inputs: constant velocity, time-optimal (LM), refined (NL1) ...")
    inits = {kind: stage.initial_input(kind) for kind in stage.INITIAL_INPUTS}
    K, R = settings.iterations, settings.realizations
    k_after = min(AFTER, K)
    k_first, k_last = min(10, K), K

    # every LM study sweeps the whole grid of exponents, so that all four share one
    # compilation (LM's QPs cost little); the comparison studies keep the row of c
    grid_c = tuple(sorted({settings.c, *settings.c_grid, *COMPARE_C}))
    jobs = [("init_xi", name, "constant_velocity") for name in models]
    jobs += [("inits", name, kind) for name in models for kind in ("time_optimal", "refined")]
    jobs += [("c_grid", "LM", "time_optimal")]
    runs, timings = {}, {}
    for group, name, kind in tqdm.tqdm(jobs, desc="studies", unit="study", disable=not progress):
        t0 = time.perf_counter()
        cs = grid_c if name == "LM" else (settings.c,)
        policy = jaxilc.SQPILC(problem, models[name], step_size=jaxilc.power_decay(settings.eta0, settings.c),
                               jacobian=jacobians[name], constant_jacobian=name == "LM")
        res = jaxilc.study(policy, truth, inits[kind], iterations=K, realizations=R, noise_std=settings.noise_std,
                           seed=settings.seed, over=(lambda p: p.step_size.c, np.asarray(cs)))
        runs[group, name, kind] = res if group == "c_grid" else _row(res, cs.index(settings.c))
        timings[f"{group}/{name}/{kind}"] = round(time.perf_counter() - t0, 2)
        say(f"  {group:8s} {name:4s} {kind:18s} c={runs[group, name, kind].values.tolist()}: final median rms "
            f"{runs[group, name, kind].summary.median[:, -1].min() * 1e6:.2f} um ({timings[f'{group}/{name}/{kind}']:.0f} s)")

    truth_jit = jax.jit(truth)
    studies = {}
    curves_xi = {name: _band(runs["init_xi", name, "constant_velocity"].summary) for name in models}
    plots.error_vs_iteration(out / FIGURES[0], curves_xi,
                             title=f"constant-velocity initialisation, c = {settings.c}, truth {settings.truth.upper()}")
    studies["error_vs_iteration_init_xi"] = {name: _band_um(b) for name, b in curves_xi.items()}

    curves_inits = {f"{name}, {kind.replace('_', '-')}": _band(runs["inits", name, kind].summary)
                    for name in models for kind in ("time_optimal", "refined")}
    plots.error_vs_iteration(out / FIGURES[1], curves_inits, title=f"time-optimal and refined initialisations, c = {settings.c}")
    studies["error_vs_iteration_inits"] = {label: _band_um(b) for label, b in curves_inits.items()}

    t = np.arange(problem.n_samples) * problem.dt
    after = {}
    for name, figure in zip(models, FIGURES[2:4]):
        u = runs["init_xi", name, "constant_velocity"].result.u[0, 0]  # c, realization 0
        before_err = np.asarray(truth_jit(u[0])) - xi
        after[name] = np.asarray(truth_jit(u[k_after]))
        after_err = after[name] - xi
        plots.deviation_vs_time(out / figure, t, before_err, after_err, after_label=f"after {k_after} iterations",
                                title=f"output error before and after {k_after} iterations, {name} derivatives")
        studies[figure[:-4]] = {"t_s": np.round(t, 6).tolist(), "before_um": _um(before_err), "after_um": _um(after_err),
                                "rms_before_um": float(problem.rms(before_err + xi)) * 1e6,
                                "rms_after_um": float(problem.rms(after_err + xi)) * 1e6, "after_iterations": k_after}
    initial_output = np.asarray(truth_jit(inits["constant_velocity"]))
    trajectories = {"before ILC": initial_output, **{f"after {k_after} iterations, {n}": after[n] for n in models}}
    plots.xy_detail(out / FIGURES[4], xi, trajectories, band=20e-6, title=f"before and after {k_after} iterations")
    studies["xy_detail"] = {"target_mm": np.round(xi * 1e3, 7).tolist(),
                            **{label: np.round(v * 1e3, 7).tolist() for label, v in trajectories.items()}}

    grid = runs["c_grid", "LM", "time_optimal"]
    rms = grid.result.rms  # (C, R, K+1)
    normalised = {f"c = {c:.1f}": np.median(rms[i] / rms[i, :, :1], axis=0)
                  for i, c in enumerate(grid.values) if any(np.isclose(c, COMPARE_C))}
    plots.normalised_vs_iteration(out / FIGURES[5], normalised, title="LM, time-optimal initialisation")
    studies["normalised_vs_iteration"] = {label: np.round(v, 8).tolist() for label, v in normalised.items()}

    in_grid = np.array([any(np.isclose(c, settings.c_grid)) for c in grid.values])
    c_vals = grid.values[in_grid]
    at = {f"after {k} iterations": {"median": grid.summary.median[in_grid, k], "lo": grid.summary.q05[in_grid, k],
                                    "hi": grid.summary.q95[in_grid, k]} for k in sorted({k_first, k_last})}
    plots.rms_vs_c(out / FIGURES[6], c_vals, at, title="LM, time-optimal initialisation")
    studies["rms_vs_c"] = {"c": c_vals.tolist(), **{label: _band_um(b) for label, b in at.items()}}

    finals = {"constant_velocity": curves_xi["LM"]["median"][-1],
              **{kind: runs["inits", "LM", kind].summary.median[0, -1] for kind in ("time_optimal", "refined")}}
    spreads = {"constant_velocity": (curves_xi["LM"]["lo"][-1], curves_xi["LM"]["hi"][-1]),
               **{kind: (runs["inits", "LM", kind].summary.q05[0, -1], runs["inits", "LM", kind].summary.q95[0, -1])
                  for kind in ("time_optimal", "refined")}}
    grid_medians = {"c": c_vals, "first": at[f"after {k_first} iterations"]["median"], "k_first": k_first,
                    "last": at[f"after {k_last} iterations"]["median"], "k_last": k_last}
    findings = _findings(curves_xi, finals, spreads, grid_medians)

    say("prediction-error table ...")
    results = {
        "sigma_um": stage.sigma_table(),
        "initial_rms_um": {kind: float(problem.rms(truth_jit(u))) * 1e6 for kind, u in inits.items()},
        "studies": studies,
        "findings": findings,
        "settings": {**settings._asdict(), "compare_c": list(COMPARE_C), "after_iterations": k_after,
                     "figures": list(FIGURES), "seconds": round(time.perf_counter() - start, 1),
                     "seconds_per_study": timings, "jaxilc": jaxilc.__version__},
    }
    write_json(out / "results.json", results)
    return results


def print_summary(results: dict) -> None:
    """The table a user reads at the end of a run."""
    print("\nprediction error sigma (um):", ", ".join(f"{k.upper()} {v:.2f}" for k, v in results["sigma_um"].items()))
    print("initial rms (um):", ", ".join(f"{k} {v:.1f}" for k, v in results["initial_rms_um"].items()))
    xi = results["studies"]["error_vs_iteration_init_xi"]
    print(f"\n{'derivatives':12s} {'rms at 0':>10s} {'final median':>13s} {'5-95 %':>19s}")
    for name, band in xi.items():
        print(f"{name:12s} {band['median'][0]:8.2f} um {band['median'][-1]:10.2f} um "
              f"{band['lo'][-1]:8.2f}-{band['hi'][-1]:.2f} um")
    print()
    for f in results["findings"]:
        print(f"[{'reproduced' if f['reproduced'] else 'NOT reproduced':>14s}] {f['finding']}\n{'':17s}{f['evidence']}")
    print(f"\n{results['settings']['seconds']:.0f} s in all")
