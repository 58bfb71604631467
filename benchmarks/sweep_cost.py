"""What a resumable sweep costs against one in-memory study, and what each executor costs.

Run: ``python benchmarks/sweep_cost.py [--repeats R] [--realizations R]``

1. Engines (why Dask): start-up of a one-worker local cluster, the round trip of a task that
   does nothing (median of 50), shut-down; Dask's ``LocalCluster`` and, if installed, Ray.
2. Sweeps on real workloads, 4 values of c × ``--realizations`` realizations, K = 5, 1 µm
   noise, width 8: :func:`jaxilc.study` in memory (the anchor), :func:`jaxilc.sweep` in this
   process, and on a local Dask cluster of 1 worker × 1 thread and of 2 workers × 1 thread.
   Each figure is the wall time of a whole call, compile included (what a user pays once per
   sweep; a Dask worker compiles each sweep's program again), then, for study and the
   in-process sweep, the median of ``--repeats`` compiled repeats. Workloads (``tune_cost.py``'s):
   the letter (``jaxilc.stage``, N = 314, NL2 as the machine) with LM and with NL1 derivatives,
   and the rounded square of ``bench_qp.py`` (nonlinear servo model and plant), a task the
   sweep was not written around.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import jaxilc


def _noop(x):
    return x


def engines():
    from dask.distributed import Client, LocalCluster

    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None)
    client = Client(cluster)
    start = time.perf_counter() - t0
    client.submit(_noop, 0).result()
    trips = []
    for i in range(50):
        t0 = time.perf_counter()
        client.submit(_noop, i, pure=False).result()
        trips.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    client.close()
    cluster.close()
    print(f"{'Dask LocalCluster':22s} start {start:6.2f} s  task round trip {statistics.median(trips) * 1e3:6.1f} ms"
          f"  shut-down {time.perf_counter() - t0:5.2f} s")
    try:
        import ray
    except ImportError:
        print("Ray: not installed (pip install ray)")
        return
    t0 = time.perf_counter()
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    start = time.perf_counter() - t0
    noop = ray.remote(_noop)
    ray.get(noop.remote(0))
    trips = []
    for i in range(50):
        t0 = time.perf_counter()
        ray.get(noop.remote(i))
        trips.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    ray.shutdown()
    print(f"{'Ray (local)':22s} start {start:6.2f} s  task round trip {statistics.median(trips) * 1e3:6.1f} ms"
          f"  shut-down {time.perf_counter() - t0:5.2f} s")


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def bench(folder, policy, plant, u0, cs, R, K, repeats) -> str:
    """One row of the table: study, sweep in process, sweep on local Dask clusters."""
    from dask.distributed import Client, LocalCluster

    runs = iter(range(10**6))

    def study():
        return jaxilc.study(policy, plant, u0, iterations=K, realizations=R, noise_std=1e-6,
                            over=(lambda p: p.step_size.c, cs))

    def sweep(executor=None):
        return jaxilc.sweep(policy, plant, u0, folder / str(next(runs)), iterations=K, realizations=R,
                            params={"c": lambda p: p.step_size.c}, grid={"c": cs}, noise_std=1e-6, width=8,
                            executor=executor, progress=False)

    first_study, ref = timed(study)
    first_sweep, res = timed(sweep)
    assert np.allclose(res.result["rms"], ref.result.rms, rtol=1e-9), "sweep and study disagree"
    med_study = statistics.median(timed(study)[0] for _ in range(repeats))
    med_sweep = statistics.median(timed(sweep)[0] for _ in range(repeats))
    dask = []
    for workers in (1, 2):
        with LocalCluster(n_workers=workers, threads_per_worker=1, dashboard_address=None) as cluster, \
                Client(cluster) as client:
            seconds, out = timed(lambda c=client: sweep(jaxilc.executors.DaskExecutor(c)))
        same = all(np.array_equal(out.result[k], res.result[k]) for k in res.result)
        dask.append(f"{seconds:6.1f}{'' if same else ' (bits differ!)'}")
    return (f"{first_study:6.1f} / {med_study:5.2f} {first_sweep:6.1f} / {med_sweep:5.2f} "
            f"{dask[0]:>9s} {dask[1]:>9s}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--realizations", type=int, default=16)
    args = parser.parse_args()
    print(f"jaxilc {jaxilc.__version__}, jax {jax.__version__}, {jax.devices()[0].platform}\n")
    engines()
    cs = np.array([0.2, 0.4, 0.6, 0.9])
    R, K = args.realizations, 5
    print(f"\nsweeps: {len(cs)} values of c x {R} realizations, K = {K}, width 8; seconds")
    print(f"{'workload':26s} {'study':>14s} {'sweep':>14s} {'dask 1x1':>9s} {'dask 2x1':>9s}"
          f"  (first call / compiled median)")
    tmp = Path(tempfile.mkdtemp())
    from tune_cost import workloads  # the same three workloads as the tuning benchmark

    for w, (name, policy, plant, u0) in enumerate(workloads()):
        print(f"{name:26s} {bench(tmp / str(w), policy, plant, u0, cs, R, K, args.repeats)}")
    print("\nsweep/study (compiled) is the cost of chunking and files; a Dask figure includes starting")
    print("the sweep's program on each worker (one compile per worker per sweep).")


if __name__ == "__main__":
    main()
