"""What limits NL1/NL2's σ: the simulator's terms, the data's size, the network's width.

Run: ``python benchmarks/model_limits.py [--set NAME=X,Y ...] [--hammerstein A] [--train-count C]
[--epochs E] [--window W] [--hidden H ...] [--learning-rate LR] [--memory]``

Generates the identification data (:func:`jaxilc.stage.make_dataset`'s families, the
trained ones) from the simulator with the given :class:`jaxilc.stage.StageParams` fields
changed (``--set coulomb=0,0 stiction=0,0``: no friction), fits LM on it and prints LM's σ
per family on fresh trajectories; with ``--epochs`` > 0 it then trains a
:class:`jaxilc.models.WindowedMLP` of ``--window`` samples (80: NL1, 200: NL2) the way the
shipped ones start (standardised features, least-squares shortcut, ``y = u + MLP``) but
with Adam on minibatches of 512 *samples* drawn from the precomputed windows of all
trajectories (one epoch: every sample once), and prints its σ per family, its last
training loss and best validation rms. ``--memory`` prints, per family, the share of the
simulator's linearised input-output map (``dy/du - I`` along test trajectories) at lags a
window of 40, 80 or 200 samples cannot see. Also prints the linearised closed loop's slowest
time constant at rest and in motion (friction off): the memory a window must cover.
``--hammerstein A`` replaces the simulator by :func:`jaxilc.stage.hammerstein` of amplitude A
(the case study's second stage at A = 600e-6): ``y = u + h * (A tanh(u̇ / 5 mm/s))`` per
axis, the friction's sign of the *reference's* velocity through a fixed linear filter ``h``
(unit DC gain, 8 Hz, ζ 0.7, 80 lags): friction that does not act on a velocity the error
itself moves. Nothing here changes the shipped
models.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from jaxilc import stage
from jaxilc.models import WindowedMLP, as_plant, fit, fit_lifted_linear
from jaxilc.models._windowed import history_windows
from jaxilc.stage import _data, _models
from jaxilc.stage._simulator import DT, _checked, _substep


def slowest_time_constant(params) -> float:
    """Slowest time constant (s) of the closed loop linearised at rest (zero input)."""
    p, zero = _checked(params), jnp.zeros(2)

    def flat_step(x):
        return jnp.stack(_substep(p, tuple(x.reshape(6, 2)), zero, zero)).ravel()

    ev = np.linalg.eigvals(np.asarray(jax.jacfwd(flat_step)(jnp.zeros(12))))
    s = np.log(ev[np.abs(ev) > 1e-12].astype(complex)) / (DT / p.substeps)
    return -1.0 / s.real.max()


def sensitivity_tail(params, tests, lags=(40, 80, 200), count=3) -> dict:
    """Per family, the share of the linearised input-output map's energy that lies at lags of
    at least ``lags`` samples: ``sum |J(t, s) - I|^2`` over ``t - s >= L`` divided by the sum
    over ``t >= s``, with ``J = dy/du`` of the simulator along ``count`` test trajectories.
    What a window of ``L`` samples cannot see, to first order."""
    sim = stage.simulator(params)
    shares = {}
    for family, (u, _) in tests.items():
        rows = []
        for traj in u[:count]:
            n = traj.shape[0]
            J = np.asarray(jax.jacfwd(sim)(traj)).reshape(n, 2, n, 2) - np.einsum("ts,ij->tisj", np.eye(n), np.eye(2))
            energy = (J**2).sum(axis=(1, 3))
            lag = np.subtract.outer(np.arange(n), np.arange(n))
            rows.append([energy[lag >= L].sum() / energy[lag >= 0].sum() for L in lags])
        shares[family] = np.mean(rows, axis=0)
    return shares


def train_on_samples(window, hidden, train, validation, epochs, batch=512, learning_rate=3e-3):
    """A WindowedMLP (y = u + MLP) started like the shipped ones, then Adam on minibatches
    of samples; returns (model, last training rms, best validation rms), metres."""
    model = WindowedMLP(window, hidden=hidden, output_scale=1e-3, rngs=nnx.Rngs(0))
    fit(model, train, validation, base=_models._tracks, epochs=1, learning_rate=0.0, batch_size=len(train.u))
    features = jax.vmap(lambda u: history_windows(u, window))
    x_tr, x_va = (features(d.u).reshape(-1, 2 * window) for d in (train, validation))
    y_tr, y_va = ((d.y - d.u).reshape(-1, 2) for d in (train, validation))
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    def loss(p, x, y):
        return jnp.mean((nnx.merge(graphdef, p, rest).head(x) - y) ** 2)

    per_epoch = len(x_tr) // batch
    tx = optax.adam(optax.cosine_decay_schedule(learning_rate, epochs * per_epoch))

    @jax.jit
    def epoch(p, opt, key):
        order = jax.random.permutation(key, len(x_tr))[: per_epoch * batch].reshape(per_epoch, batch)

        def step(carry, idx):
            p, opt = carry
            value, grads = jax.value_and_grad(loss)(p, x_tr[idx], y_tr[idx])
            updates, opt = tx.update(grads, opt, p)
            return (optax.apply_updates(p, updates), opt), value

        (p, opt), values = jax.lax.scan(step, (p, opt), order)
        return p, opt, values.mean()

    validate = jax.jit(loss)
    opt, key, best, best_params, last = tx.init(params), jax.random.key(0), np.inf, params, np.nan
    for _ in range(epochs):
        key, sub = jax.random.split(key)
        params, opt, last = epoch(params, opt, sub)
        v = float(validate(params, x_va, y_va))
        if v < best:
            best, best_params = v, params
    nnx.update(model, best_params)
    return model, float(np.sqrt(last)), float(np.sqrt(best))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", nargs="*", default=[], metavar="NAME=X,Y", help="StageParams fields to change")
    parser.add_argument("--train-count", type=int, default=_models.DEFAULT_TRAINING.sizes[0],
                        help="training trajectories per family (shipped: 120)")
    parser.add_argument("--epochs", type=int, default=0, help="epochs of the sample-minibatch training (0: LM only)")
    parser.add_argument("--window", type=int, default=80)
    parser.add_argument("--hidden", type=int, nargs="+", default=list(_models.DEFAULT_TRAINING.hidden))
    parser.add_argument("--learning-rate", type=float, default=3e-3, help="start of the cosine decay")
    parser.add_argument("--hammerstein", type=float, default=None, metavar="A",
                        help="train on the plant u + h * (A tanh(du/dt / 5 mm/s)) instead of the simulator, A in m")
    parser.add_argument("--memory", action="store_true",
                        help="also print the share of the linearised map's energy at lags >= 40, 80, 200 samples")
    args = parser.parse_args()
    if args.hammerstein is not None and (args.memory or args.set):
        parser.error("--hammerstein replaces the simulator: --set and --memory do not apply")
    changes = {}
    for item in args.set:
        name, _, values = item.partition("=")
        changes[name] = tuple(float(v) for v in values.split(","))
    params = stage.StageParams()._replace(**changes)
    moving = params._replace(coulomb=(0.0, 0.0), stiction=(0.0, 0.0))
    print(f"changes {changes or 'none'}; slowest time constant at rest {slowest_time_constant(params) * 1e3:.0f} ms, "
          f"in motion (friction off) {slowest_time_constant(moving) * 1e3:.0f} ms")
    t0 = time.perf_counter()
    source = {"params": params} if args.hammerstein is None else {"plant": stage.hammerstein(args.hammerstein)}
    if args.hammerstein is not None:
        print(f"the plant: u + h * ({args.hammerstein * 1e6:g} um tanh(du/dt / 5 mm/s)), not the simulator")
    train = _data.split("train", 0, args.train_count, **source)
    validation = _data.split("validation", 0, 20, **source)
    tests = {f: _data.split("test", 0, 20, families=(f,), noise_std=0.0, **source) for f in _data.FAMILIES}

    def sigma(fn):
        fn = jax.jit(jax.vmap(fn))
        return {f: float(np.std(np.asarray(fn(u) - y))) * 1e6 for f, (u, y) in tests.items()}

    def show(label, row, extra=""):
        print(f"  {label:6s}" + "".join(f"{row[f]:14.1f}" for f in _data.FAMILIES) + extra, flush=True)

    print("  sigma (um) " + "".join(f"{f[:13]:>14s}" for f in _data.FAMILIES) + f"   ({', '.join(_data.HELD_OUT)} held out)")
    lm = sigma(fit_lifted_linear(train.u, train.y))
    show("LM", lm)
    if args.memory:
        tail = sensitivity_tail(params, tests)
        for i, L in enumerate((40, 80, 200)):
            show(f">={L}", {f: 100 * v[i] for f, v in tail.items()}, "   % of |dy/du - I|^2 at lags >= L samples")
    if args.epochs:
        model, last, best = train_on_samples(args.window, tuple(args.hidden), train, validation, args.epochs,
                                             learning_rate=args.learning_rate)
        nl = sigma(as_plant(model, base=_models._tracks))
        show(f"W={args.window}", nl, f"   train {last * 1e6:.1f}, validation {best * 1e6:.1f} um; "
             f"LM/NN held out {lm[_data.HELD_OUT[0]] / nl[_data.HELD_OUT[0]]:.1f}")
    print(f"  {args.train_count} trajectories per family, {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
