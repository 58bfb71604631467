"""A step's cost before and after a change: the same letter workloads timed on two source
trees, in one run, alternating.

Run: ``python benchmarks/ab_step.py OLD_TREE NEW_TREE [--rounds 3] [--iterations 10]
[--repeats 3]`` where each tree is a checkout of jaxilc (``git worktree add /tmp/old REV``);
``--worker`` is what each round runs inside a tree.

Each round starts one process per tree (old first, then new, so that neither always goes
first on a warm machine) with that tree first on ``sys.path``. The process builds the case
study's letter (NL2 as the machine, 1 µm noise, constant-velocity start, c = 0.5), walks
``--iterations`` steps of each workload, and times ``policy.step`` again on each of those
(state, measurement) pairs, compiled, the median of ``--repeats``; and it times a vmapped
batch of 16 LM runs of 10 iterations (``jax.vmap`` of ``jaxilc.run`` over the noise keys,
compiled, the median of ``--repeats``) at η0 = 1 and 0.3. Printed: per workload the median
over iterations and rounds for each tree, and new / old.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

WORKLOADS = (("LM", 1.0), ("LM", 0.3), ("NL1", 1.0), ("NL1", 0.3))


def worker(iterations: int, repeats: int) -> dict:
    # only the public API here, and no bench_qp (which imports jaxilc's internals): the
    # worker must run on an older tree too
    import jax

    import jaxilc
    from jaxilc import stage

    nl2 = stage.load_model("nl2")
    problem, u0 = stage.problem(), stage.initial_input("constant_velocity")
    measure = jax.jit(lambda u, k: nl2(u) + 1e-6 * jax.random.normal(k, u.shape))
    out = {}
    for name, eta0 in WORKLOADS:
        kw = {"constant_jacobian": True} if name == "LM" else {}
        policy = jaxilc.SQPILC(problem, stage.load_model(name.lower()), step_size=jaxilc.power_decay(eta0, 0.5),
                               jacobian=stage.load_jacobian(name.lower()), feasible_start=False, **kw)
        key = jax.random.key(0)
        y = measure(u0, key)
        state = policy.init(u0, y)
        pairs = []
        for i in range(iterations):
            pairs.append((state, y))
            state, _ = policy.step(state, y)
            y = measure(policy.input(state), jax.random.fold_in(key, i + 1))
        times = []
        for s, y in pairs:
            runs = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(policy.step(s, y))
                runs.append(time.perf_counter() - t0)
            times.append(statistics.median(runs))
        out[f"{name}, η0 = {eta0:g}"] = times
    keys = jax.random.split(jax.random.key(0), 16)
    for eta0 in (1.0, 0.3):
        policy = jaxilc.SQPILC(problem, stage.load_model("lm"), step_size=jaxilc.power_decay(eta0, 0.5),
                               jacobian=stage.load_jacobian("lm"), constant_jacobian=True, feasible_start=False)
        batch = jax.jit(jax.vmap(lambda k, p=policy: jaxilc.run(p, nl2, u0, 10, key=k, noise_std=1e-6).status))
        jax.block_until_ready(batch(keys))
        runs = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(batch(keys))
            runs.append(time.perf_counter() - t0)
        out[f"batch of 16 LM runs × 10 iterations, η0 = {eta0:g}"] = [statistics.median(runs)]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trees", nargs="*", help="OLD_TREE NEW_TREE")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.iterations, args.repeats)))
        return
    if len(args.trees) != 2:
        parser.error("give two trees: OLD_TREE NEW_TREE")
    trees = [Path(t).resolve() for t in args.trees]
    for tree in trees:
        if not (tree / "jaxilc" / "__init__.py").exists():
            parser.error(f"{tree} is not a jaxilc source tree")
    times = {tree: {} for tree in trees}
    for r in range(args.rounds):
        for tree in trees:
            env = {**os.environ, "PYTHONPATH": str(tree)}
            done = subprocess.run([sys.executable, __file__, "--worker", "--iterations", str(args.iterations),
                                   "--repeats", str(args.repeats)], env=env, cwd=tree, check=True,
                                  capture_output=True, text=True)
            for label, t in json.loads(done.stdout.strip().splitlines()[-1]).items():
                times[tree].setdefault(label, []).extend(t)
            print(f"round {r + 1} done: {tree}", file=sys.stderr)
    old, new = trees
    print(f"Medians over {args.iterations} iterations × {args.rounds} rounds, ms per step (a batch: per batch) "
          "(letter, NL2 machine, constant-velocity start, c = 0.5):\n")
    print("| workload | old | new | new / old |\n|---|---:|---:|---:|")
    for label in times[old]:
        a, b = (1e3 * statistics.median(times[t][label]) for t in (old, new))
        print(f"| {label} | {a:.1f} | {b:.1f} | {b / a:.2f} |")


if __name__ == "__main__":
    main()
