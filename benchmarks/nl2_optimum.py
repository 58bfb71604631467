"""The paper's side note, tested: with NL2 as both model and machine, is SQP-ILC's fixed
point the optimum of the NL2 problem itself?

Run: ``python benchmarks/nl2_optimum.py [--iterations K]`` (needs cyipopt: ``apt-get install
coinor-libipopt-dev liblapack-dev libblas-dev && pip install cyipopt``).

Two routes to the same problem, both from the time-optimal start (and IPOPT once more from
SQP-ILC's last input, to see whether it finds a lower cost near it):

- **the NLP**: :math:`\\min_u J(u, \\mathrm{NL2}(u))` under the v/a/j limits (linear rows) and
  the workspace (:math:`\\mathrm{NL2}(u) \\in \\mathcal W`, nonlinear), solved by IPOPT
  (cyipopt) with exact first derivatives from JAX and, as the Lagrangian's
  Hessian: by default the Gauss–Newton one, :math:`R + F^\\top Q F` with ``F`` NL2's
  Jacobian (the model's curvature left out), or ``--hessian lbfgs`` (IPOPT's
  limited-memory quasi-Newton) or ``exact`` (the Lagrangian's by ``jax.hessian``, about a
  minute an evaluation on 2 cores); IPOPT's default tolerance 1e-8, the problem scaled for
  it (the input by its size, each limit row by its largest entry: the jerk rows carry
  1/dt³);
- **SQP-ILC**: ``jaxilc.run`` of ``SQPILC(problem, NL2, jacobian=load_jacobian("nl2"))`` on
  NL2 itself, no noise, full steps (η = 1) and diminishing ones (η0 = 1, c = 0.5), ``K``
  iterations.

Printed for each: the rms of NL2's output against the target, the cost J, the largest
limit excess, ``‖u − u*‖∞ / ‖u*‖∞`` against ``u*``, the input of lowest cost that any route
found, the full QP step from the route's input (zero at a KKT point) and how far along it
NL2's linearisation holds (NL2 is a LeakyReLU network: piecewise linear), the last step's
norm and the wall time (compilation included, and the NLP's JAX functions compiled before its clock).
"""

from __future__ import annotations

import argparse
import time

import cyipopt
import jax
import jax.numpy as jnp
import numpy as np

import jaxilc
from jaxilc import stage
from jaxilc._qp import limit_rows


def nlp_optimum(problem, model, jacobian, u0, tol, hessian, max_iter, near=False):
    """IPOPT on min J(u, model(u)) s.t. limits and workspace: (u*, seconds, iterations, status,
    message). Scaled for IPOPT: the input by 1/‖u0‖∞, each limit row by its largest entry
    (the jerk rows carry 1/dt³), the workspace rows by the workspace's size. ``near``: u0 is
    taken as close to the answer (a small initial barrier, slacks barely pushed off their
    bounds) instead of IPOPT's default start."""
    shape, n = u0.shape, u0.size
    G, lo, hi = (np.asarray(a) for a in limit_rows(problem, jnp.zeros(shape)))  # lo <= G vec(u) <= hi
    ws_lo, ws_hi = (np.broadcast_to(np.asarray(b, float), problem.target.shape).ravel() for b in problem.workspace)
    unflat = lambda x: x.reshape(shape)
    f = jax.jit(lambda x: problem.cost(unflat(x), model(unflat(x))))
    grad = jax.jit(jax.grad(lambda x: problem.cost(unflat(x), model(unflat(x)))))
    out = jax.jit(lambda x: model(unflat(x)).ravel())
    jac_out = jax.jit(lambda x: jacobian(unflat(x)))

    def lagrangian(x, sigma, lam):
        return sigma * problem.cost(unflat(x), model(unflat(x))) + jnp.dot(lam, model(unflat(x)).ravel())

    R, Q = (np.asarray(a) for a in problem.cost_hessian(shape[1]))

    def gauss_newton(x, sigma, lam):  # J's Hessian without the model's curvature, R + FᵀQF
        F = jacobian(unflat(x))
        return sigma * (R + F.T @ Q @ F)

    hess = jax.jit(jax.hessian(lagrangian) if hessian == "exact" else gauss_newton)
    rows, cols = np.tril_indices(n)
    m_lin = G.shape[0]
    # the constraints' sparsity (IPOPT factors its KKT system sparsely): the limit rows' own
    # nonzeros, and the model's Jacobian within the band its nonzeros span at u0 (a window
    # model's output depends on a window of inputs only)
    F0 = np.asarray(jacobian(u0))
    i_nz, j_nz = np.nonzero(F0)
    below, above = int(np.max(i_nz - j_nz)), int(np.max(j_nz - i_nz))
    i_all, j_all = np.indices(F0.shape)
    in_band = (i_all - j_all <= below + shape[1]) & (j_all - i_all <= above + shape[1])
    g_rows, g_cols = np.nonzero(G)
    f_rows, f_cols = np.nonzero(in_band)
    structure = (np.concatenate([g_rows, m_lin + f_rows]), np.concatenate([g_cols, f_cols]))

    class NLP:
        def objective(self, x):
            return float(f(x))

        def gradient(self, x):
            return np.asarray(grad(x))

        def constraints(self, x):
            return np.concatenate([G @ x, np.asarray(out(x))])

        def jacobianstructure(self):
            return structure

        def jacobian(self, x):
            F = np.asarray(jac_out(x))
            assert not np.any(F[~in_band]), "the model's Jacobian left its band"
            return np.concatenate([G[g_rows, g_cols], F[f_rows, f_cols]])

        def hessianstructure(self):
            return rows, cols

        def hessian(self, x, lagrange, obj_factor):
            return np.asarray(hess(x, obj_factor, lagrange[m_lin:]))[rows, cols]

        def intermediate(self, alg_mod, it, obj, inf_pr, inf_du, *rest):
            iterations.append(it)
            if it % 100 == 0:
                print(f"  IPOPT iteration {it}: J = {obj:.8g}, primal infeasibility {inf_pr:.1e}, "
                      f"dual infeasibility {inf_du:.1e} ({time.perf_counter() - t0:.0f} s)", flush=True)

    x0 = np.asarray(u0).ravel()
    for fn in (f, grad, out, jac_out):  # compiled before the clock starts
        jax.block_until_ready(fn(x0))
    if hessian == "lbfgs":
        del NLP.hessianstructure, NLP.hessian
    else:
        jax.block_until_ready(hess(x0, 1.0, np.zeros(ws_lo.size)))
    iterations = []
    nlp = cyipopt.Problem(n=n, m=m_lin + ws_lo.size, problem_obj=NLP(), lb=np.full(n, -1e20), ub=np.full(n, 1e20),
                          cl=np.concatenate([lo, ws_lo]), cu=np.concatenate([hi, ws_hi]))
    ws_size = np.where(np.isfinite(ws_hi - ws_lo), ws_hi - ws_lo, 1.0)
    nlp.set_problem_scaling(obj_scaling=1.0, x_scaling=np.full(n, 1.0 / np.abs(x0).max()),
                            g_scaling=np.concatenate([1.0 / np.abs(G).max(1), 1.0 / ws_size]))
    nlp.add_option("nlp_scaling_method", "user-scaling")
    if near:
        for option, value in (("mu_init", 1e-8), ("bound_push", 1e-10), ("bound_frac", 1e-10),
                              ("slack_bound_push", 1e-10), ("slack_bound_frac", 1e-10)):
            nlp.add_option(option, value)
    nlp.add_option("tol", tol)
    nlp.add_option("max_iter", max_iter)
    nlp.add_option("print_level", 0)
    if hessian == "lbfgs":
        nlp.add_option("hessian_approximation", "limited-memory")
    t0 = time.perf_counter()
    x, info = nlp.solve(x0)
    seconds = time.perf_counter() - t0
    return unflat(jnp.asarray(x)), seconds, iterations[-1], info["status"], info["status_msg"]


def along_the_step(model, jacobian, u, du, points=2001):
    """Where the QP's linear model of ``model`` holds along the step ``u -> u + du``:
    ``(kinks, t_exact, error)``. With :math:`e(t) = \\|m(u + t\\,du) - m(u) - t F du\\| /
    \\|t F du\\|` on a grid of ``points`` values of ``t`` in (0, 1]: ``t_exact``, the last
    ``t`` before :math:`e` exceeds 1e-6 (1 if never), and ``error`` = :math:`e(1)`. For a
    smooth model :math:`e(1) = O(\\|du\\|)`, so it vanishes as the steps shrink; for a
    piecewise-linear one (a LeakyReLU network) :math:`e = 0` up to the first kink and stays
    of order one past it, however short the step. ``kinks``: the grid intervals where the
    second difference of :math:`t \\mapsto m(u + t\\,du)` exceeds 1e4 round-offs (a lower
    bound on the kinks the step crosses)."""
    t = jnp.linspace(0.0, 1.0, points)
    ys = jax.lax.map(lambda s: model(u + s * du).ravel(), t, batch_size=64)
    lin = jacobian(u) @ du.ravel()
    e = jnp.linalg.norm(ys[1:] - ys[0] - t[1:, None] * lin, axis=1) / (t[1:] * jnp.linalg.norm(lin))
    over = np.flatnonzero(np.asarray(e) > 1e-6)
    t_exact = 1.0 if over.size == 0 else float(t[over[0]])
    d2 = jnp.abs(ys[2:] - 2 * ys[1:-1] + ys[:-2]).max(1)
    kinks = int(jnp.sum(d2 > 1e4 * jnp.finfo(ys.dtype).eps * jnp.abs(ys).max()))
    return kinks, t_exact, float(e[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--tol", type=float, default=1e-8, help="IPOPT's tol (its default)")
    parser.add_argument("--max-iter", type=int, default=1000, help="IPOPT's iteration limit")
    parser.add_argument("--hessian", choices=("gauss-newton", "lbfgs", "exact"), default="gauss-newton")
    args = parser.parse_args()
    problem, nl2, jac = stage.problem(), stage.load_model("nl2"), stage.load_jacobian("nl2")
    u0 = stage.initial_input("time_optimal")
    rows = []
    for label, c in (("SQP-ILC, eta = 1", 0.0), ("SQP-ILC, eta0 = 1, c = 0.5", 0.5)):
        policy = jaxilc.SQPILC(problem, nl2, jacobian=jac, step_size=jaxilc.power_decay(1.0, c))
        t0 = time.perf_counter()
        res = jaxilc.run(policy, nl2, u0, args.iterations)
        jax.block_until_ready(res.u)
        seconds = time.perf_counter() - t0
        rejected = int(jaxilc.Status.rejected(res.status).sum())
        rows.append((label, res.u[-1], res, seconds, f"{rejected} of {args.iterations} steps rejected"))
    for label, start, near in (("time-optimal start", u0, False), ("SQP-ILC's last input (c = 0.5)", rows[-1][1], True)):
        u_nlp, t_nlp, its, status, message = nlp_optimum(problem, nl2, jac, start, args.tol, args.hessian,
                                                         args.max_iter, near)
        rows.insert(len(rows) - 2, (f"NLP (IPOPT, {args.hessian} Hessian) from the {label}", u_nlp, None, t_nlp,
                                    f"{its} IPOPT iterations, status {status}: {message.decode()}"))
    # stationarity of each answer: the full SQP step (η = 1) that the QP takes from it, zero
    # exactly at a KKT point of the NLP (model = machine, no noise: the QP's gradient is ∇J)
    full_step = jaxilc.SQPILC(problem, nl2, jacobian=jac, step_size=jaxilc.power_decay(1.0, 0.0))

    def stationarity(u):
        one = jaxilc.run(full_step, nl2, u, 1)
        du = one.u[1] - one.u[0]
        return float(jnp.abs(du).max()) / float(jnp.abs(u).max()), along_the_step(nl2, jac, u, du)

    u_star = min((r[1] for r in rows), key=lambda u: float(problem.cost(u, nl2(u))))  # the lowest cost found
    scale = float(jnp.abs(u_star).max())
    print(f"NL2 as model and machine, time-optimal start, no noise; SQP-ILC {args.iterations} iterations\n")
    print("u*: the input of lowest cost any route found\n")
    print("full QP step: ‖Δu‖∞/‖u‖∞ of the SQP step with η = 1 from the route's input (0 at a KKT point);"
          " along it, the kinks of NL2 it crosses, the fraction t of it over which NL2's linearisation is exact"
          " (to 1e-6) and the linearisation's relative error at its end\n")
    print("| route | rms (um) | cost J | limit excess | ‖u − u*‖∞/‖u*‖∞ | full QP step | kinks | exact to t | "
          "error at t = 1 | last step norm | s | note |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for label, u, res, seconds, note in rows:
        y = nl2(u)
        step = "–" if res is None else f"{float(res.step_norm[-1]):.2e}"
        size, (kinks, t_exact, error) = stationarity(u)
        print(f"| {label} | {float(problem.rms(y)) * 1e6:.3f} | {float(problem.cost(u, y)):.6g} | "
              f"{float(problem.limit_excess(u)):.1e} | {float(jnp.abs(u - u_star).max()) / scale:.2e} | "
              f"{size:.1e} | {kinks} | {t_exact:.3g} | {error:.2e} | {step} | {seconds:.1f} | {note} |")
    for label, _, res, _, _ in rows:
        if res is None:
            continue
        rms = np.asarray(res.rms) * 1e6
        marks = [k for k in (1, 5, 10, 20, 50, 100, 200, 400) if k <= args.iterations]
        print(f"\n{label}: rms (um) after " + ", ".join(f"{k}: {rms[k]:.3f}" for k in marks))


if __name__ == "__main__":
    main()
