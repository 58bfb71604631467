"""Every policy on the same tasks: rms per experiment, and how far each one's inputs leave
the v/a/j limits (the classic laws do not know them; SQP-ILC's QP keeps them).

Tasks: the letter 'r' (NL2 as the machine, LM's constant Jacobian G as the model) and the
demo servo with strong friction (a linear servo model). Every policy gets the same budget
of experiments, the same noise (1 µm, seed 0) and the same start; model-free ILC spends two
experiments per step. The heuristic law is designed with ``jaxilc.lifted_convergence`` on G
(lead and gain with the smallest spectral radius of Q(I - LG)). Prints a table and writes
``docs/figures/policies_<task>.png`` and ``heuristic_condition_<task>.png`` (the design's
frequency-domain condition on G, ``jaxilc.frequency_condition``).

    python benchmarks/compare_policies.py [--experiments 20] [--out docs/figures]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxilc
from jaxilc import plots


def limit_ratio(problem, u) -> np.ndarray:
    """``max_n max |∂ⁿu| / limit_n`` per trial (≤ 1: every limit met)."""
    ratios = [jnp.max(jnp.abs(jax.vmap(lambda x, n=n: problem.difference(x, n))(u)) / lim, axis=(1, 2))
              for n, lim in problem.limits()]
    return np.asarray(jnp.max(jnp.stack(ratios), axis=0))


def letter():
    from jaxilc import stage

    problem = stage.problem()
    u0 = stage.initial_input("constant_velocity")
    model = stage.load_model("lm")
    return "letter", problem, stage.load_model("nl2"), model, np.asarray(stage.load_jacobian("lm")(u0)), u0


def servo():
    from jaxilc.demo import lissajous_target, servo_plant

    dt = 1 / 400
    target = lissajous_target(dt=dt)
    problem = jaxilc.TrackingProblem(target, dt, Qa=1e6, Ra=1e-2, v_max=2.0, a_max=2.0, j_max=500.0)
    model = servo_plant(dt, friction=0.0, coupling=0.0)
    G = np.asarray(jaxilc.model_jacobian(model, target))
    return "servo", problem, servo_plant(dt, friction=2.0), model, G, target


def heuristic_design(problem, G):
    """The (lead, kp, q_cutoff) of a grid with the smallest spectral radius of Q(I - LG)."""
    best = None
    for lead in range(0, 9, 2):
        for kp in (0.3, 0.6, 1.0):
            for cutoff in (None, 40.0):
                policy = jaxilc.HeuristicILC(problem, kp=kp, lead=lead, q_cutoff=cutoff)
                rho = float(jaxilc.lifted_convergence(policy, G).spectral_radius)
                if best is None or rho < best[0]:
                    best = (rho, policy, f"lead {lead}, kp {kp}, Q {cutoff} Hz")
    return best


def policies(problem, model, G):
    Q = float(problem.Qa[0, 0])
    lam = float(np.linalg.eigvalsh(Q * G.T @ G).max())
    rho, heuristic, design = heuristic_design(problem, G)
    probe = 0.02 * float(jnp.max(jnp.abs(problem.target)))
    return {
        # every law from the same start, applied as given (SQP-ILC's default would project it)
        "SQP-ILC (c = 0.5)": jaxilc.SQPILC(problem, model, jacobian=G, step_size=jaxilc.power_decay(1.0, 0.5),
                                           feasible_start=False),
        "norm-optimal (s = 1e-2 λmax)": jaxilc.NormOptimalILC(problem, model, input_change_weight=1e-2 * lam,
                                                              jacobian=G),
        "gradient (β = 1/λmax)": jaxilc.GradientILC(problem, model, gain=1.0 / lam, jacobian=G),
        f"heuristic ({design}, ρ = {rho:.3f})": heuristic,
        "model-free (β = 1/λmax)": jaxilc.ModelFreeILC(problem, gain=1.0 / lam, probe=probe),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiments", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("docs/figures"))
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    K = args.experiments
    for name, problem, truth, model, G, u0 in (letter(), servo()):
        t0 = time.perf_counter()
        chosen = policies(problem, model, G)
        runs = {label: jaxilc.run(p, truth, u0, K, key=jax.random.key(0), noise_std=jaxilc.NOISE_STD)
                for label, p in chosen.items()}
        heuristic = next(label for label in chosen if label.startswith("heuristic"))
        cond = jaxilc.frequency_condition(chosen[heuristic], G)
        plots.convergence_gain(args.out / f"heuristic_condition_{name}.png", cond.frequency_hz,
                               {heuristic: cond.gain}, title=f"{name}: the heuristic design on the model G")
        print(f"\n{name}: N = {problem.n_samples}, {K} experiments after the first, 1 um noise "
              f"({time.perf_counter() - t0:.0f} s); the start uses {limit_ratio(problem, u0[None])[0]:.2f}x "
              f"the limits; the heuristic design's sup |Q(1 - LG)| on G: {float(cond.worst):.3f}")
        marks = sorted({0, 5, 10, K})
        print(f"  {'policy':58s} " + " ".join(f"{'rms@' + str(k):>9s}" for k in marks)
              + f" {'limits max':>11s} {'failed':>6s}")
        print(f"  {'':58s} " + " ".join(" " * 9 for _ in marks) + f" {'(trials 1+)':>11s}")
        fig, (ax_rms, ax_lim) = plt.subplots(1, 2, figsize=(11, 4))
        for label, res in runs.items():
            rms, ratio = 1e6 * np.asarray(res.rms), limit_ratio(problem, res.u)
            failed = int(np.sum(np.asarray(res.status) != jaxilc.Status.SOLVED))
            print(f"  {label:58s} " + " ".join(f"{rms[k]:7.1f}um" for k in marks)
                  + f" {ratio[1:].max():10.2f}x {failed:6d}")
            ax_rms.semilogy(rms, label=label)
            ax_lim.semilogy(ratio, label=label)
        ax_rms.set(xlabel="experiment", ylabel="rms error (µm)", title=f"{name}: rms per experiment")
        ax_lim.axhline(1.0, color="k", lw=0.8, ls="--")
        ax_lim.set(xlabel="experiment", ylabel="max |∂ⁿu| / limit", title="input limits (≤ 1: met)")
        ax_rms.legend(fontsize=7)
        fig.tight_layout()
        args.out.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.out / f"policies_{name}.png", dpi=110)
        plt.close(fig)


if __name__ == "__main__":
    main()
