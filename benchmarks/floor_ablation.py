"""Where the case study's error floor comes from: the optimum of the letter's problem on LM,
with each term of the problem taken away in turn, and on smaller or rounded letters.

Run: ``python benchmarks/floor_ablation.py [--iterations K]``

LM is affine, so with LM as both the machine and the model, exact derivatives, a full step
(η = 1) and no noise, SQP-ILC's fixed point is the problem's own optimum: the lowest rms any
input can reach under those weights and limits on LM. For each variant the script prints
that floor (the rms after ``K`` iterations, and the last step's norm to show it has
settled), the two terms of the cost at the end (tracking Σ e'Qa e and Ra Σ |∂²u|²), and the
share of the squared error within ±6 samples of the letter's sharp corners (heading change
above 30° on the unrounded letter). Variants, on the 9 x 15 mm letter and on the study's
target (``stage.target``): the paper's problem (v, a, j limits, Ra = 1e-2, the workspace),
Ra = 0 (limits only), no limits (Ra only), each limit alone; then the full problem on the
letter at 1, 3/4, 1/2, 0.3, 0.25 and 0.2 of its size with its corners rounded by 0, 4, 8 and 12 samples
(``stage.letter_r(scale=, rounding=)``), with the target's own largest acceleration and
jerk against the limits (above 1: the limit binds at the corners). Where the default active-set backend refuses a QP (Ra = 0 leaves the condensed
Hessian singular: LM's Jacobian is rank-deficient), the variant is solved with ProxSuite
and marked.
"""

from __future__ import annotations

import argparse

import jax.numpy as jnp
import numpy as np

import jaxilc
from jaxilc import stage


def corners(target, degrees: float = 30.0) -> np.ndarray:
    """Samples of the closed path ``target`` where the heading turns by more than ``degrees``."""
    step = np.diff(np.vstack([target, target[:1]]), axis=0)
    heading = np.arctan2(step[:, 1], step[:, 0])
    turn = np.abs(np.angle(np.exp(1j * (heading - np.roll(heading, 1)))))
    return np.nonzero(turn > np.radians(degrees))[0]


def floor(target, lm, jacobian, iterations, *, sharp=None, Ra=1e-2, v=2.0, a=2.0, j=500.0, workspace=True,
          solver="active_set"):
    """The floor on ``target``; corner shares at the corners of ``sharp`` (default: ``target``)."""
    problem = jaxilc.TrackingProblem(target, stage.DT, Qa=1e6, Ra=Ra, v_max=v, a_max=a, j_max=j,
                                     workspace=stage.WORKSPACE if workspace else None)
    policy = jaxilc.SQPILC(problem, lm, step_size=jaxilc.constant(1.0), jacobian=jacobian,
                           constant_jacobian=True, tol=0.0, solver=solver)
    res = jaxilc.run(policy, lm, target, iterations)
    u = res.u[-1]
    e = np.asarray(lm(u) - target)
    tracking = float(np.einsum("ia,ab,ib->", e, np.asarray(problem.Qa), e))
    acc = np.asarray(problem.difference(u, 2))
    effort = float(Ra * np.sum(acc**2))
    near = np.zeros(len(target), bool)
    for c in corners(np.asarray(target if sharp is None else sharp)):
        near[np.arange(c - 6, c + 7) % len(target)] = True
    share = float(np.sum(e[near] ** 2) / np.sum(e**2))
    ok = bool(np.all(np.asarray(res.status) == jaxilc.Status.SOLVED))
    return float(res.rms[-1]), float(res.step_norm[-1]), tracking, effort, share, ok


def _row(name, target, lm, jacobian, iterations, **kw):
    rms, step, tracking, effort, share, ok = floor(jnp.asarray(target), lm, jacobian, iterations, **kw)
    flag = ""
    if not ok:  # LM's Jacobian is rank-deficient: with Ra = 0 the condensed P is singular,
        # which the active-set backend (it factors P) refuses; ProxSuite does not need P > 0
        rms, step, tracking, effort, share, ok = floor(jnp.asarray(target), lm, jacobian, iterations,
                                                       solver="proxsuite", **kw)
        flag = "  (ProxSuite: the active set refused the singular P)" + ("" if ok else ", failed too")
    print(f"{name:46s} {rms * 1e6:7.1f} um {step:10.1e} {tracking:9.3f} {effort:9.3f} {100 * share:7.0f} %{flag}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=6)
    args = parser.parse_args()
    lm, jacobian = stage.load_model("lm"), stage.load_jacobian("lm")
    K = args.iterations
    none = {"v": None, "a": None, "j": None}
    terms = [
        ("paper: v, a, j limits, Ra = 1e-2, workspace", {}),
        ("limits only (Ra = 0)", {"Ra": 0.0}),
        ("Ra only (no limits)", none),
        ("v limit alone, Ra = 1e-2", none | {"v": 2.0}),
        ("a limit alone, Ra = 1e-2", none | {"a": 2.0}),
        ("j limit alone, Ra = 1e-2", none | {"j": 500.0}),
        ("v and j limits, Ra = 0", {"a": None, "Ra": 0.0}),
    ]
    header = (f"{'variant':46s} {'floor':>10s} {'last step':>10s} {'tracking':>9s} {'Ra term':>9s} {'corners':>8s}")
    print(f"floors on LM (LM as machine and model, eta = 1, no noise, K = {K}); cost terms at the end; "
          "corner share = squared error within +-6 samples of a sharp corner of the unrounded letter")
    letters = {"the 9 x 15 mm letter, sharp corners": (1.0, 0.0),
               f"the study's target (x {stage.TARGET_SCALE:g}, rounding {stage.TARGET_ROUNDING:g})":
               (stage.TARGET_SCALE, stage.TARGET_ROUNDING)}
    for title, (scale, rounding) in letters.items():
        print(f"\n{title}\n{header}")
        xi, sharp = stage.letter_r(scale=scale, rounding=rounding), stage.letter_r(scale=scale)
        for name, kw in terms:
            _row(name, xi, lm, jacobian, K, sharp=sharp, **kw)
    print("\nthe full problem on letters of other sizes and corner roundings (samples of the Gaussian)")
    print(f"{'letter':46s} {'floor':>10s} {'last step':>10s} {'tracking':>9s} {'Ra term':>9s} {'corners':>8s}"
          f" {'max a/a_max':>12s} {'max j/j_max':>12s}")
    for scale in (1.0, 0.75, 0.5, 0.3, 0.25, 0.2):
        for rounding in (0.0, 4.0, 8.0, 12.0):
            xi = stage.letter_r(scale=scale, rounding=rounding)
            prob = stage.problem()
            a = float(np.abs(np.asarray(prob.difference(xi, 2))).max() / float(prob.a_max))
            j = float(np.abs(np.asarray(prob.difference(xi, 3))).max() / float(prob.j_max))
            name = f"x {scale:g} ({9 * scale:g} x {15 * scale:g} mm), rounding {rounding:g}"
            rms, step, tracking, effort, share, ok = floor(jnp.asarray(xi), lm, jacobian, K,
                                                           sharp=stage.letter_r(scale=scale))
            print(f"{name:46s} {rms * 1e6:7.1f} um {step:10.1e} {tracking:9.3f} {effort:9.3f} {100 * share:7.0f} %"
                  f" {a:12.2f} {j:12.2f}" + ("" if ok else "  (a QP failed)"))


if __name__ == "__main__":
    main()
