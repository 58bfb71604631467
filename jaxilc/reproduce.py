"""``jaxilc reproduce``: the paper's study (§5) on the precision-stage case study.

The studies, their settings and the rules that judge the findings are the case study's
(:func:`jaxilc.stage.run_studies`); this module writes one PNG per paper figure and ``results.json`` (the
numbers behind every figure, the σ table, the settings and which findings reproduce), each
atomically; ``results.json`` is written last, so its presence means the run completed.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from jaxilc._files import atomic_write
from jaxilc.stage import (
    COMPARE_C,
    FULL,
    QUICK,
    STAGES,
    TRUTHS,
    Settings,
    check_settings,
    findings,
    hypothesis,
)
from jaxilc.stage._paper import AFTER

__all__ = ["COMPARE_C", "FIGURES", "FULL", "QUICK", "STAGES", "TRUTHS", "Settings", "check_settings", "findings",
           "hypothesis"]

FIGURES = (
    "error_vs_iteration_init_xi.png",
    "error_vs_iteration_inits.png",
    "deviation_vs_time_lm.png",
    "deviation_vs_time_nl1.png",
    "xy_detail.png",
    "normalised_vs_iteration.png",
    "rms_vs_c.png",
    "model_errors_along.png",
)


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


def output_acceleration(runs: dict, machines: dict, dt: float) -> dict:
    r"""The largest acceleration :math:`\max_t |\partial^2 y(t)| / \Delta t^2` (m/s²) of each
    machine's answer ``y = machine(u)``, and of ``u`` itself (``"input"``), over every input
    ``u`` that each study of ``runs`` applied: every c, realization and iterate, the start
    included. Returns ``{"per_study": {job: {"inputs": count, "input": …, name: …}},
    "max": {"input": …, name: …}}`` for ``machines = {name: plant}``."""
    import jax
    import jax.numpy as jnp

    inputs = {"/".join(job): np.asarray(r.result.u).reshape(-1, *r.result.u.shape[-2:]) for job, r in runs.items()}
    stacked = np.concatenate(list(inputs.values()))
    splits = np.cumsum([len(u) for u in inputs.values()])[:-1]
    peaks = {}
    for name, plant in {"input": lambda u: u, **machines}.items():
        peak = jax.jit(lambda us, plant=plant: jax.lax.map(
            lambda u: jnp.abs(jnp.diff(plant(u), n=2, axis=0)).max(), us, batch_size=256))
        peaks[name] = np.split(np.asarray(peak(stacked)) / dt**2, splits)
    return {"per_study": {job: {"inputs": len(u), **{name: float(p[i].max()) for name, p in peaks.items()}}
                          for i, (job, u) in enumerate(inputs.items())},
            "max": {name: float(max(a.max() for a in p)) for name, p in peaks.items()}}


def reproduce(out, settings: Settings = FULL, *, force: bool = False, progress: bool = True) -> dict:
    """Run the study with ``settings``, write the figures and ``results.json`` to ``out``;
    returns the results."""
    import jax
    import tqdm

    import jaxilc
    from jaxilc import plots, stage

    settings = check_settings(settings)
    out = Path(out)
    check_out(out, force)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    say = tqdm.tqdm.write if progress else (lambda *_: None)

    problem, truth, inits, runs, timings = stage.run_studies(settings, progress)
    xi = np.asarray(problem.target)
    models = ("LM", "NL1")
    K = settings.iterations
    k_after = min(AFTER, K)
    k_first, k_last = min(10, K), K

    truth_jit = jax.jit(truth)
    regime = (f"{settings.stage} stage, η0 = {settings.eta0:g}, noise σ = {settings.noise_std * 1e6:g} µm, "
              f"R = {settings.realizations}, truth {settings.truth.upper()}")
    studies = {}
    curves_xi = {name: _band(runs["init_xi", name, "constant_velocity"].summary) for name in models}
    plots.error_vs_iteration(out / FIGURES[0], curves_xi,
                             title=f"constant-velocity initialisation, c = {settings.c:g}; {regime}")
    studies["error_vs_iteration_init_xi"] = {name: _band_um(b) for name, b in curves_xi.items()}

    curves_inits = {f"{name}, {kind.replace('_', '-')}": _band(runs["inits", name, kind].summary)
                    for name in models for kind in ("time_optimal", "refined")}
    plots.error_vs_iteration(out / FIGURES[1], curves_inits, title=f"time-optimal and refined initialisations, c = {settings.c:g}; {regime}")
    studies["error_vs_iteration_inits"] = {label: _band_um(b) for label, b in curves_inits.items()}

    t = np.arange(problem.n_samples) * problem.dt
    after = {}
    for name, figure in zip(models, FIGURES[2:4]):
        u = runs["init_xi", name, "constant_velocity"].result.u[0, 0]  # c, realization 0
        before_err = np.asarray(truth_jit(u[0])) - xi
        after[name] = np.asarray(truth_jit(u[k_after]))
        after_err = after[name] - xi
        plots.deviation_vs_time(out / figure, t, before_err, after_err, after_label=f"after {k_after} iterations",
                                title=f"output error before and after {k_after} iterations, {name} derivatives, "
                                f"realization 0; c = {settings.c:g}; {regime}")
        studies[figure[:-4]] = {"t_s": np.round(t, 6).tolist(), "before_um": _um(before_err), "after_um": _um(after_err),
                                "rms_before_um": float(problem.rms(before_err + xi)) * 1e6,
                                "rms_after_um": float(problem.rms(after_err + xi)) * 1e6, "after_iterations": k_after}
    initial_output = np.asarray(truth_jit(inits["constant_velocity"]))
    trajectories = {"before ILC": initial_output, **{f"after {k_after} iterations, {n}": after[n] for n in models}}
    plots.xy_detail(out / FIGURES[4], xi, trajectories, band=20e-6, dt=problem.dt,
                    title=f"before and after {k_after} iterations, realization 0; c = {settings.c:g}; {regime}")
    studies["xy_detail"] = {"target_mm": np.round(xi * 1e3, 7).tolist(),
                            **{label: np.round(v * 1e3, 7).tolist() for label, v in trajectories.items()}}

    grid = runs["c_grid", "LM", "time_optimal"]
    rms = grid.result.rms  # (C, R, K+1)
    normalised = {f"c = {c:.1f}": np.median(rms[i] / rms[i, :, :1], axis=0)
                  for i, c in enumerate(grid.values) if any(np.isclose(c, COMPARE_C))}
    plots.normalised_vs_iteration(out / FIGURES[5], normalised,
                                  title=f"median over realizations, LM, time-optimal initialisation; {regime}")
    studies["normalised_vs_iteration"] = {label: np.round(v, 8).tolist() for label, v in normalised.items()}

    in_grid = np.array([any(np.isclose(c, settings.c_grid)) for c in grid.values])
    c_vals = grid.values[in_grid]
    at = {f"after {k} iterations": {"median": grid.summary.median[in_grid, k], "lo": grid.summary.q05[in_grid, k],
                                    "hi": grid.summary.q95[in_grid, k]} for k in sorted({k_first, k_last})}
    plots.rms_vs_c(out / FIGURES[6], c_vals, at, title=f"LM, time-optimal initialisation; {regime}")
    studies["rms_vs_c"] = {"c": c_vals.tolist(), **{label: _band_um(b) for label, b in at.items()}}

    say("models' errors along the iterates ...")
    along = {}
    for name in models:
        u = runs["init_xi", name, "constant_velocity"].result.u[0]  # (R, K+1, N, 2), c = settings.c
        sigma = stage.errors_along(u, stage=settings.stage)  # pair -> (R, K+1), µm
        along[f"{name} run"] = {pair: {"median": np.median(s, axis=0), "lo": np.quantile(s, 0.05, axis=0),
                                       "hi": np.quantile(s, 0.95, axis=0)} for pair, s in sigma.items()}
    plots.model_errors_along(out / FIGURES[7], {run: {pair: {k: v * 1e-6 for k, v in band.items()}
                                                       for pair, band in curves.items()}
                                                 for run, curves in along.items()},
                             title=f"models against the simulator ('stage') and against NL2 on each run's inputs u_k, "
                             f"constant-velocity start, c = {settings.c:g}\n{regime}")
    studies["model_errors_along"] = {run: {pair: {k: np.round(v, 4).tolist() for k, v in band.items()}
                                           for pair, band in curves.items()} for run, curves in along.items()}

    finals = {"constant_velocity": curves_xi["LM"]["median"][-1],
              **{kind: runs["inits", "LM", kind].summary.median[0, -1] for kind in ("time_optimal", "refined")}}
    spreads = {"constant_velocity": (curves_xi["LM"]["lo"][-1], curves_xi["LM"]["hi"][-1]),
               **{kind: (runs["inits", "LM", kind].summary.q05[0, -1], runs["inits", "LM", kind].summary.q95[0, -1])
                  for kind in ("time_optimal", "refined")}}
    grid_medians = {"c": c_vals, "first": at[f"after {k_first} iterations"]["median"], "k_first": k_first,
                    "last": at[f"after {k_last} iterations"]["median"], "k_last": k_last}
    judged = findings(curves_xi, finals, spreads, grid_medians)
    by_start = {"constant_velocity": curves_xi,
                **{kind: {name: _band(runs["inits", name, kind].summary) for name in models}
                   for kind in ("time_optimal", "refined")}}
    hypothesis_verdict = {"hypothesis": stage.HYPOTHESIS,
                          "per_start": {kind: hypothesis(curves) for kind, curves in by_start.items()}}

    say("the machine's output acceleration on every input ...")
    machines = {settings.truth: truth} if settings.truth == "stage" else {settings.truth: truth, "stage": stage.plant(settings.stage)}
    accelerations = output_acceleration(runs, machines, problem.dt)

    say("prediction-error table ...")
    rejected = {"/".join(job): int(jaxilc.Status.rejected(r.result.status).sum()) for job, r in runs.items()}
    results = {
        "sigma_um": stage.sigma_table(stage=settings.stage),
        "rejected_steps": {"per_study": rejected, "of_steps_each": {"/".join(job): int(np.asarray(r.result.status).size)
                                                                   for job, r in runs.items()}},
        "initial_rms_um": {kind: float(problem.rms(truth_jit(u))) * 1e6 for kind, u in inits.items()},
        "output_acceleration_m_s2": accelerations,
        "studies": studies,
        "findings": judged,
        "hypothesis": hypothesis_verdict,
        "settings": {**settings._asdict(), "compare_c": list(COMPARE_C), "after_iterations": k_after,
                     "figures": list(FIGURES), "seconds": round(time.perf_counter() - start, 1),
                     "seconds_per_study": timings, "jaxilc": jaxilc.__version__},
    }
    write_json(out / "results.json", results)
    return results


def print_summary(results: dict) -> None:
    """The table a user reads at the end of a run."""
    print("\nprediction error sigma (um), trained / held-out families:",
          ", ".join(f"{k.upper()} {v['trained']:.2f} / {v['held_out']:.2f}" for k, v in results["sigma_um"].items()))
    print("initial rms (um):", ", ".join(f"{k} {v:.1f}" for k, v in results["initial_rms_um"].items()))
    peak = results["output_acceleration_m_s2"]["max"]
    print("largest output acceleration on every input the studies applied (m/s^2):",
          ", ".join(f"{'the ' + k if k == 'input' else k.upper()} {v:.2f}" for k, v in peak.items()))
    xi = results["studies"]["error_vs_iteration_init_xi"]
    print(f"\n{'derivatives':12s} {'rms at 0':>10s} {'final median':>13s} {'5-95 %':>19s}")
    for name, band in xi.items():
        print(f"{name:12s} {band['median'][0]:8.2f} um {band['median'][-1]:10.2f} um "
              f"{band['lo'][-1]:8.2f}-{band['hi'][-1]:.2f} um")
    print()
    rejected = {job: n for job, n in results["rejected_steps"]["per_study"].items() if n}
    if rejected:
        total = results["rejected_steps"]["of_steps_each"]
        print("WARNING: steps rejected (a failed QP or measurement; the input stayed where it was, see "
              "jaxilc.Status): " + ", ".join(f"{job} {n} of {total[job]}" for job, n in rejected.items()))
    for f in results["findings"]:
        print(f"[{'reproduced' if f['reproduced'] else 'NOT reproduced':>14s}] {f['finding']}\n{'':17s}{f['evidence']}")
    h = results["hypothesis"]
    print(f"\nthe paper's hypothesis, '{h['hypothesis']}', on the {results['settings']['stage']} stage "
          "(NL1's derivatives faster or lower than LM's):")
    for kind, verdict in h["per_start"].items():
        print(f"[{'holds' if verdict['holds'] else 'does not hold':>14s}] from the {kind.replace('_', '-')} start"
              f"\n{'':17s}{verdict['evidence']}")
    print(f"\n{results['settings']['seconds']:.0f} s in all")
